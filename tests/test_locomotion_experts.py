"""The experts' learning-curve figure (experiments/locomotion_experts.py)."""

import json

from pebl.experiments.locomotion_experts import expert_runs, panel_title, write_expert_curves


def test_the_figure_draws_every_task_with_a_curve_and_nothing_without(tmp_path):
    assert write_expert_curves(tmp_path) is None and not (tmp_path / "curves.png").exists()
    hopper, cheetah = tmp_path / "hopper", tmp_path / "halfcheetah"
    hopper.mkdir()
    cheetah.mkdir()
    history = [{"step": s, "eval_return_mean": s / 100, "eval_return_std": 1.0} for s in (1, 2)]
    (hopper / "history.json").write_text(json.dumps(history))
    (hopper / "expert.json").write_text(
        json.dumps(
            {
                "chosen": {"step": 2, "return_mean": 3.0},
                "candidates": [{"step": 1, "return_mean": 1.0}, {"step": 2, "return_mean": 3.0}],
            }
        )
    )
    (hopper / "medium.json").write_text(json.dumps({"step": 1, "eval_return_mean": 1.0}))
    (cheetah / "history.json").write_text('[{"step": 1, "eval_ret')  # a run still writing it
    assert expert_runs(tmp_path) == ["hopper", "halfcheetah"]
    out = write_expert_curves(tmp_path)
    assert out == tmp_path / "curves.png" and out.stat().st_size > 0


def test_a_run_ended_early_says_so_in_its_panel_title():
    ended = {"ended_at_step": 900_000, "planned_steps": 1_000_000}
    assert panel_title("halfcheetah", ended) == "halfcheetah (ended at 900k of 1000k steps)"
    assert panel_title("hopper", {"ended_at_step": 10, "planned_steps": 10}) == "hopper"
    assert panel_title("hopper", {}) == panel_title("hopper", None) == "hopper"
    assert panel_title("walker2d", None, 10_000.0) == "walker2d (running: 10k steps)"
    assert panel_title("walker2d", {}, 10_000.0) == "walker2d"  # an expert chosen: finished
