"""Shared fixtures: literature presets without warnings, frictionless variants."""

from __future__ import annotations

import dataclasses
import warnings

import pytest

from needle_id.params import LuGreParams, needle_preset, tissue_preset


@pytest.fixture(scope="session")
def needle():
    """Brachytherapy needle of Table II (radius-derived A and I)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return needle_preset("brachytherapy-18G")


@pytest.fixture(scope="session")
def gelatin():
    """Gelatin preset with needle-id's cutting scale and friction."""
    return tissue_preset("gelatin")


def frictionless(name: str):
    """A tissue preset with friction switched off (as in the MODEL-NOTES reference cases)."""
    return dataclasses.replace(tissue_preset(name), friction=LuGreParams.none())


@pytest.fixture(scope="session")
def gelatin_nf():
    """Frictionless gelatin preset."""
    return frictionless("gelatin")


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker Dask LocalCluster on loopback (one per test module), always closed."""
    from needle_id.pipeline.executor import DaskExecutor

    ex = DaskExecutor(workers=2, dashboard=False)
    try:
        ex.client.wait_for_workers(2, timeout=60)
        yield ex
    finally:
        ex.close()
