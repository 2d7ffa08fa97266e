"""The ``cell_overhead`` benchmark at a tiny budget: output structure only (no timing asserts)."""

import json

import pytest

from mbb_suite import bench
from mbb_suite.experiments import runner
from mbb_suite.rl.ppo import MBBPPO

COMPONENTS = {"evaluate", "ghost critic fit", "checkpoint saves", "CSV rows (excl. evaluate)",
              "per-step callback (excl. rows)", "recordings (Rerun)", "final model.zip",
              "setup/teardown (excl. model.zip)", "rest (PPO itself: noise)"}


PATCHED = [(runner, ("evaluate", "save_checkpoint", "save_model")),
           (runner._Progress, ("_on_step", "_write_row", "_record")),
           (MBBPPO, ("learn", "collect_rollouts", "train", "_train_ghost"))]


def _own_attributes():
    """What the benchmark's timers patch, as each owner defines it (None: inherited)."""
    return {(owner.__name__, name): vars(owner).get(name) for owner, names in PATCHED for name in names}


def test_cell_overhead_reports_ratio_and_breakdown_per_variant(tmp_path, capsys):
    original = _own_attributes()
    out = tmp_path / "bench.json"
    assert bench.main(["--only", "cell_overhead", "--cell-steps", "1024", "--cell-repeats", "1",
                       "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "cell/bare<=1.2" in text and "breakdown" in text and "ghost critic fit" in text

    result = json.loads(out.read_text())["results"]["cell_overhead"]
    assert "error" not in result
    assert result["steps"] == 1024 and result["repeats"] == 1 and result["target_cell_over_bare"] == 1.2
    assert result["cell_settings"]["eval_every"] == runner.RunConfig(task="car").eval_every
    assert set(result["variants"]) == {"baseline", "vi-fixed"}
    for name, v in result["variants"].items():
        assert v["lam"] == 0.95
        for key in ("bare_steps_per_s", "cell_steps_per_s", "ratio", "cpu_ratio", "component_ratio"):
            assert isinstance(v[key], float) and v[key] > 0, (name, key)
        assert len(v["ratios"]) == len(v["cpu_ratios"]) == 1
        assert isinstance(v["pass"], bool) and isinstance(v["cpu_pass"], bool)
        assert set(v["components"]) == COMPONENTS
        for comp in v["components"].values():
            assert {"seconds", "calls", "of_bare", "projected_300k_calls", "projected_300k_seconds"} <= set(comp)
        pair = v["median_pair"]
        assert pair["bare"]["steps"] == pair["cell"]["steps"] == 1024
    # a default cell reads no ghost V^pi, so none is fitted (RunConfig.wants_ghost); the bare arms have none
    assert result["variants"]["vi-fixed"]["components"]["ghost critic fit"]["calls"] == 0
    assert result["variants"]["baseline"]["components"]["ghost critic fit"]["calls"] == 0
    assert "ghost" not in result["variants"]["vi-fixed"]["median_pair"]["bare"]["calls"]

    assert _own_attributes() == original      # every timing wrapper is removed again


def test_cell_set_parses_runconfig_fields_and_refuses_the_fixed_ones():
    assert bench._cell_settings(["ghost_critic=false", "replay_every=50", "snapshot_iterations=[1, 2]"]) == {
        "ghost_critic": False, "replay_every": 50, "snapshot_iterations": (1, 2)}
    for bad in ("lam=1", "seed=3", "nonsense=1", "ghost_critic"):
        with pytest.raises(ValueError, match="--cell-set"):
            bench._cell_settings([bad])
