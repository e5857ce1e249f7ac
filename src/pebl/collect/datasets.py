"""Data set files by environment id: what ``pebl make-data`` writes and what the experiment
grids build before their runs.

* ``minatar:<game>``: ε-greedy play of an expert (:func:`make_minatar_dataset`; the committed
  expert of the game, ``builtin``, or an expert file);
* ``maze2d:<maze>[-dense]``: the D4RL planner recipe
  (:func:`pebl.collect.maze2d.make_maze2d_dataset`);
* ``mujoco:<task>-<kind>``: D4RL's locomotion recipe from the policies of one of pebl's online
  SAC runs (:func:`make_locomotion_dataset`).

:func:`make_dataset` dispatches on the id, with each family's default size, and refuses before
collecting a data set that memory cannot hold.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from pebl.errors import PeblError

if TYPE_CHECKING:
    from pebl.data import Transitions

#: the ``expert`` that names the committed expert of a game (``src/pebl/assets/experts/``)
BUILTIN = "builtin"
#: transitions of a MinAtar data set when no size is given
MINATAR_DEFAULT_STEPS = 50_000


def expert_path(game: str, expert: str = BUILTIN) -> Path:
    """The committed expert for ``game`` (``builtin``) or a user-given expert file."""
    if expert != BUILTIN:
        return Path(expert)
    path = Path(str(resources.files("pebl") / "assets" / "experts" / f"{game}.pt"))
    if not path.is_file():
        have = sorted(p.stem for p in path.parent.glob("*.pt"))
        raise PeblError(f"no built-in expert for {game!r}; built-in: {', '.join(have) or 'none'}")
    return path


def make_minatar_dataset(
    game: str,
    epsilon: float,
    steps: int,
    seed: int,
    out: str | Path,
    expert: str = BUILTIN,
    compress: bool = True,
    progress: bool = True,
) -> Transitions:
    """``steps`` transitions of ``expert``'s ε-greedy play of ``game`` (stream seed ``seed``),
    written to ``out`` (gzip HDF5 unless ``compress`` is false); returns the data set."""
    from pebl.collect.dqn_expert import load_expert
    from pebl.collect.epsilon_greedy import generate_epsilon_greedy
    from pebl.data import save_hdf5

    net, meta = load_expert(expert_path(game, expert))
    if meta.get("game") != game:
        raise PeblError(f"expert is for {meta.get('game')!r}, not {game!r}")
    data = generate_epsilon_greedy(net, game, epsilon, steps, seed, progress=progress)
    data.attrs["expert"] = str(expert)
    save_hdf5(data, out, compression="gzip" if compress else None)
    return data


def make_locomotion_dataset(
    name: str,
    size: int,
    seed: int,
    policy_dir: str | Path,
    out: str | Path,
    compress: bool = True,
    progress: bool = True,
) -> Transitions:
    """The data set ``mujoco:<name>`` (``pebl.collect.locomotion.generate_locomotion`` from the
    SAC run in ``policy_dir``), written to ``out`` (gzip HDF5 unless ``compress`` is false)."""
    from pebl.collect.locomotion import generate_locomotion
    from pebl.data import save_hdf5

    data = generate_locomotion(name, seed, policy_dir, size, progress=progress)
    save_hdf5(data, out, compression="gzip" if compress else None)
    return data


def check_data_fits(env_id: str, steps: int) -> None:
    """Refuse, before collecting, a data set of ``steps`` transitions that memory cannot hold:
    its observations and next observations alone take at least a byte per entry."""
    import math

    from pebl.envs import env_spaces
    from pebl.memory import check_fits

    obs_shape, _ = env_spaces(env_id)
    check_fits(2 * steps * math.prod(obs_shape), f"a data set of {steps} steps")


def make_dataset(
    env: str,
    out: str | Path,
    steps: int | None = None,
    seed: int = 0,
    epsilon: float | None = None,
    expert: str = BUILTIN,
    policy_dir: str | Path | None = None,
    compress: bool = True,
) -> Transitions:
    """Generate the data set ``env`` names (module docstring) and write it to ``out``.

    ``steps`` (default: MinAtar 50 000; maze2d D4RL's 1M / 2M / 4M; locomotion 1M), ``seed``:
    the data seed. MinAtar needs ``epsilon`` and takes ``expert``; locomotion reads its
    policies from ``policy_dir`` (default ``results/locomotion/experts/<task>``). maze2d files
    are always gzip-compressed.
    """
    from pebl.envs.minatar import GAMES

    family, _, name = env.partition(":")
    if family == "minatar":
        if name not in GAMES:
            raise PeblError(f"unknown MinAtar game {name!r}; choose from {', '.join(GAMES)}")
        if epsilon is None:
            raise PeblError("MinAtar data sets need --epsilon")
        size = steps or MINATAR_DEFAULT_STEPS
        check_data_fits(env, size)
        return make_minatar_dataset(name, epsilon, size, seed, out, expert, compress)
    if family == "maze2d":
        from pebl.collect.maze2d import DEFAULT_STEPS, make_maze2d_dataset
        from pebl.envs.maze2d import parse_maze2d_name

        maze, reward_type = parse_maze2d_name(name)
        size = steps or DEFAULT_STEPS[maze]
        check_data_fits(env, size)
        return make_maze2d_dataset(maze, size, seed, out, reward_type, progress=True)
    if family == "mujoco":
        from pebl.collect.locomotion import DEFAULT_SIZE, parse_locomotion_name

        task, _ = parse_locomotion_name(name)
        size = steps or DEFAULT_SIZE
        check_data_fits(f"mujoco:{task}", size)
        policies = policy_dir or f"results/locomotion/experts/{task}"
        return make_locomotion_dataset(name, size, seed, policies, out, compress)
    raise PeblError(
        f"unknown environment {env!r}; valid: minatar:<game>, "
        "maze2d:<umaze|medium|large>[-dense], mujoco:<task>-<kind>"
    )


def write_dataset_summary(data: Transitions, out: str | Path, summary: str | Path) -> Path:
    """``summary``: a small JSON record of a generated data set (its metadata, the command,
    versions and machine; for a locomotion set D4RL's -v2 average beside its own), then the
    table ``summary.md`` of every such record in the same folder, rebuilt."""
    from pebl.envs.scores import D4RL_V2_DATASET_RETURNS, normalized_score
    from pebl.io import write_json
    from pebl.provenance import command_line, machine_info, package_versions

    summary = Path(summary)
    record: dict = {
        "command": command_line(),
        "file": str(out),
        "size": len(data),
        **{k: v for k, v in data.attrs.items()},
        "versions": package_versions(),
        "machine": machine_info(),
    }
    d4rl = D4RL_V2_DATASET_RETURNS.get(str(data.attrs.get("dataset")))
    if d4rl is not None:
        record["d4rl_v2_episode_return_mean"] = d4rl
        record["d4rl_v2_normalized_score"] = normalized_score(str(data.attrs["env"]), d4rl)
    write_json(summary, record | return_to_go_fields(data))
    write_summary_table(summary.parent)
    return summary


#: the discount of the data set's returns-to-go in its record: the algorithms' default
RETURN_TO_GO_GAMMA = 0.99


def return_to_go_fields(data: Transitions) -> dict:
    """``return_to_go_mean`` / ``_max``: the data's discounted return from each transition to
    its episode's end (``collect.locomotion.discounted_returns_to_go``, gamma 0.99), averaged
    over the transitions: what a value estimate at the data's own actions is checked against
    (``pessimism.md``). Cut at timeouts, so a lower bound where an episode timed out."""
    from pebl.collect.locomotion import discounted_returns_to_go

    ends = (data.terminals | data.timeouts).numpy()
    g = discounted_returns_to_go(data.rewards.numpy(), ends, RETURN_TO_GO_GAMMA)
    return {
        "return_to_go_gamma": RETURN_TO_GO_GAMMA,
        "return_to_go_mean": float(g.mean()),
        "return_to_go_max": float(g.max()),
    }


def add_return_to_go(summary: str | Path) -> dict:
    """Add :func:`return_to_go_fields` to an existing data-set record, from the file it names
    (records written before the fields existed); the rest of the record stays as written."""
    import json

    from pebl.data import load_dataset
    from pebl.io import write_json

    summary = Path(summary)
    record = json.loads(summary.read_text())
    fields = return_to_go_fields(load_dataset(record["file"]))
    fields["return_to_go_added_by"] = "pebl.collect.datasets.add_return_to_go"
    write_json(summary, record | fields)
    return fields


def write_summary_table(folder: str | Path) -> Path:
    """``folder/summary.md``: one row per data-set record (``*.json``) in ``folder``."""
    import json

    from pebl.io import write_lines

    folder = Path(folder)
    rows = []
    for path in sorted(folder.glob("*.json")):
        try:
            r = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            raise PeblError(f"{path}: not a data-set record (JSON)") from None
        if isinstance(r, dict) and "episode_return_mean" in r:
            rows.append(r)

    def num(v: object, fmt: str = ".1f") -> str:
        return "—" if not isinstance(v, int | float) else format(v, fmt)

    lines = [
        "Generated data sets: mean episode return (normalised score) beside D4RL's -v2 file of",
        "the same name where there is one, and each transition's discounted return to its",
        "episode's end (what a value estimate at the data's actions is checked against; cut",
        "at timeouts). Rebuilt by `pebl make-data ... --summary`.",
        "",
        "| data set | transitions | episodes | mean return (normalised) | D4RL -v2 (normalised) "
        "| policy step | seed | return to go, γ 0.99 (mean / max) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        ours = f"{num(r.get('episode_return_mean'))} ({num(r.get('normalized_score'))})"
        d4rl = r.get("d4rl_v2_episode_return_mean")
        theirs = "—" if d4rl is None else f"{num(d4rl)} ({num(r.get('d4rl_v2_normalized_score'))})"
        lines.append(
            f"| {r.get('dataset', r.get('env'))} | {r.get('size', '—')} | "
            f"{r.get('episodes', '—')} | {ours} | {theirs} | {r.get('policy_step') or '—'} | "
            f"{r.get('seed', '—')} | {num(r.get('return_to_go_mean'))} / "
            f"{num(r.get('return_to_go_max'))} |"
        )
    out = folder / "summary.md"
    write_lines(out, lines)
    return out
