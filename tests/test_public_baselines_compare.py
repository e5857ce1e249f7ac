"""benchmarks/public_baselines/compare.py: the public baselines beside pebl's runs."""

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "public_baselines" / "compare.py"


def load_script():
    spec = importlib.util.spec_from_file_location("compare_public", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))


def test_rows_pair_the_same_file_and_steps(tmp_path):
    data = "data/locomotion/hopper-medium_seed0_n1000000.hdf5"
    public = {"env": "mujoco:hopper", "dataset": data, "gradient_steps": 50000, "episodes": 10}
    write(
        tmp_path / "public_baselines/hopper-medium_cql_d3rlpy_seed0.json",
        {**public, "algo": "cql", "seed": 0, "normalized_score": 40.0},
    )
    runs = tmp_path / "locomotion/small/runs"
    for seed, score, steps in ((0, 30.0, 50000), (1, 50.0, 50000), (2, 99.0, 40000)):
        write(
            runs / f"hopper-medium_cql_seed{seed}.json",
            {
                "dataset": {"path": data},
                "gradient_steps": steps,
                "seed": seed,
                "normalized_score": score,
                "overestimation": {"mean": -2.0},
            },
        )
    text = load_script().table(tmp_path)
    row = next(line for line in text.splitlines() if "| cql |" in line)
    # the 40k-step run is left out; pebl's mean over seeds 0 and 1
    assert "40.0 (40.0; seeds 0)" in row and "40.0 (30.0, 50.0; seeds 0,1)" in row
    assert row.endswith("| -2.0 |")
    lagrange = next(line for line in text.splitlines() if "cql-lagrange" in line)
    assert "| — | — |" in lagrange  # no Lagrangian-weight run on this file


def test_lagrangian_runs_of_two_thresholds_are_two_rows_not_two_seeds(tmp_path):
    data = "data/maze2d/maze2d-umaze-v1_seed0_n1000000.hdf5"
    public = {"env": "maze2d:umaze", "dataset": data, "gradient_steps": 30000, "episodes": 100}
    write(
        tmp_path / "public_baselines/maze2d-umaze_cql_d3rlpy_seed0.json",
        {**public, "algo": "cql", "seed": 0, "normalized_score": -6.8},
    )
    for name, gap, score in (("a", 5.0, 10.7), ("b", 50.0, -14.6)):
        write(
            tmp_path / f"maze2d/cql_lagrange/umaze_{name}_seed0.json",
            {
                "dataset": {"path": data},
                "gradient_steps": 30000,
                "seed": 0,
                "normalized_score": score,
                "config": {"target_action_gap": gap},
            },
        )
    rows = [line for line in load_script().table(tmp_path).splitlines() if "cql-lagrange" in line]
    assert len(rows) == 2
    assert "τ = 5)" in rows[0] and "10.7 (10.7; seeds 0)" in rows[0]
    assert "τ = 50)" in rows[1] and "-14.6 (-14.6; seeds 0)" in rows[1]
