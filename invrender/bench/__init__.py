"""Benchmarks and reports run by ``invrender bench <name>`` (see each module's ``main``)."""
