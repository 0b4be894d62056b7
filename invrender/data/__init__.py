"""Datasets: the Mitsuba 3 scene builder and renderer, and the dataset reader/writer."""
