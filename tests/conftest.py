"""Shared fixtures: small simulated runs (fixed seeds) and the shared data folder."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def small_block():  # type: ignore[no-untyped-def]
    from eval.world import BlockConfig

    # 3 rows x 20 m: two corridors up and back, ~150 s of driving; the net over the second corridor.
    return BlockConfig(n_rows=3, row_length_m=20.0, net_rows=(1, 2), qr_rows=(0,))


def small_sim():  # type: ignore[no-untyped-def]
    from eval.simulate import BlackoutConfig, SimConfig

    # The front camera blind for 8 s in the first corridor, the rear for 3 s inside it.
    return SimConfig(blackout=BlackoutConfig(front_s=8.0, rear_s=3.0, rear_offset_s=2.0, corridor=0))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA}")
    return DATA


@pytest.fixture(scope="session")
def small_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small simulated run folder per preset (seed 3)."""
    from eval.simulate import simulate_run

    base = tmp_path_factory.mktemp("runs")
    out = {}
    for preset in ("open", "net", "net-multipath"):
        simulate_run(base / preset, seed=3, preset=preset, block=small_block(), sim=small_sim())
        out[preset] = base / preset
    return out
