"""Helpers for the fit's tests."""

from __future__ import annotations

import pytest

from invrender.fit.loop import Fitter


def interrupted_fit(dataset, cfg, out, at_step: int, monkeypatch) -> None:
    """Run a fit into ``out`` and interrupt it before step ``at_step``."""
    part = Fitter(dataset, cfg, out)
    step = part._one_step

    def interrupted():
        if part.step == at_step:
            raise KeyboardInterrupt
        return step()

    monkeypatch.setattr(part, "_one_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        part.run(progress=False)
