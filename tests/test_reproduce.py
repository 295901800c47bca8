"""benchmarks/reproduce: the grid's commands, the runner's resume logic, a smoke run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.reproduce.__main__ import main
from benchmarks.reproduce.grid import Cell, make_cells
from benchmarks.reproduce.report import (
    RunResult,
    bootstrap_interval,
    comparisons,
    paired,
    paired_comparisons,
    verdict,
)
from benchmarks.reproduce.runner import MARKER, cell_state, run_cells
from benchmarks.reproduce.spread import angle_deg, policy_spread
from services.config import load_config

REPO = Path(__file__).resolve().parents[1]

# A few hundred steps: SAC learns from step 64, PPO rolls out 16 x 8 envs.
TINY = [
    "total_steps=256",
    "eval_every=128",
    "eval_episodes=20",
    "checkpoint_every=128",
    "log_every=128",
    "sac.learning_starts=64",
    "ppo.n_steps=16",
]


def _args(root: Path, out: Path, extra: list[str]) -> list[str]:
    args = ["--tasks", "wahba", "--seeds", "0", "--root", str(root), "--out", str(out)]
    args += ["--algos", "sac,ppo", "--policies", "gpp"]
    for item in extra:
        args += ["--set", item]
    return args


def test_cells_order_and_commands() -> None:
    cells = make_cells("cpu", ["wahba"], ["sac"], ["gpp", "bpp_paper_mlp"], [0, 1], [0])
    assert [c.run_id for c in cells] == [
        "wahba-sac-gpp-s0",
        "wahba-sac-bpp_paper_mlp-s0",
        "wahba-sac-gpp-s1",
        "wahba-sac-bpp_paper_mlp-s1",
        "wahba-sac-bpp_exact-s0-launch2",
    ]
    paper = cells[1].command(REPO, Path("runs/x"), ["seed=7", "total_steps=99"])
    assert paper[:3] == ["train", "--config", "configs/wahba_sac_bpp.yaml"]
    sets = [paper[i + 1] for i, a in enumerate(paper) if a == "--set"]
    # The caller's override replaces the preset's in place; the cell's identity wins.
    assert "total_steps=99" in sets and "total_steps=15000" not in sets
    assert "seed=0" in sets and "seed=7" not in sets
    assert "head.normalizer=paper_mlp" in sets
    config = load_config(REPO / "configs/wahba_sac_bpp.yaml", sets)
    assert config.head.normalizer == "paper_mlp" and config.run_id == "wahba-sac-bpp_paper_mlp-s0"
    launch = cells[-1].command(REPO, Path("runs/x"), router="tcp/127.0.0.1:7000")
    assert launch[:5] == ["launch", "--actors", "2", "--router", "tcp/127.0.0.1:7000"]
    with pytest.raises(ValueError, match="needs a router"):
        cells[-1].command(REPO, Path("runs/x"))


def test_wahba_defaults_are_issue_23s_comparison_and_pin_each_policys_head() -> None:
    cells = make_cells("cpu", ["wahba"], ["sac"], None, None)
    assert len(cells) == 40 and {c.seed for c in cells} == set(range(10))
    assert [c.policy for c in cells[:4]] == ["gpp", "gpp_tangent", "bpp_exact", "bpp_exact_old"]
    # A caller's --set cannot turn one policy into another: the policy's settings come last.
    extra = ["head.z_bound=restoring", "head.frame=polar"]
    old = cells[3].command(REPO, Path("runs/x"), extra)
    assert old[:3] == ["train", "--config", "configs/wahba_sac_bpp.yaml"]
    sets = [old[i + 1] for i, a in enumerate(old) if a == "--set"]
    config = load_config(REPO / "configs/wahba_sac_bpp.yaml", sets)
    assert (config.head.z_bound, config.head.frame, config.head.frame_offset) == (
        "clamp",
        "gram_schmidt",
        0.0,
    )
    tangent = cells[1].command(REPO, Path("runs/x"))
    assert tangent[2] == "configs/wahba_sac_tangent.yaml"
    sets = [tangent[i + 1] for i, a in enumerate(tangent) if a == "--set"]
    assert load_config(REPO / tangent[2], sets).head.kind == "gpp_tangent"
    with pytest.raises(ValueError, match="'gpp_tangent' has no reachpose configs"):
        make_cells("cpu", ["reachpose"], ["sac"], ["gpp_tangent"], [0])
    assert {c.policy for c in make_cells("cpu", ["pickcube"], ["sac"], None, [0])} == {
        "gpp",
        "bpp_exact",
        "bpp_paper_mlp",
    }


def test_a_whole_grid_runs_through_the_service() -> None:
    """``--mode launch``: every cell, ManiSkill ones included, is a ``bpp launch`` run."""
    cells = make_cells("cpu", ["reachpose"], ["sac"], ["gpp", "bpp_exact"], [0, 1], mode="launch")
    assert [c.run_id for c in cells] == [
        f"reachpose-sac-{p}-s{s}-launch2" for s in (0, 1) for p in ("gpp", "bpp_exact")
    ]
    command = cells[1].command(REPO, Path("runs/x"), router="tcp/127.0.0.1:7000")
    assert command[:7] == ["launch", "--actors", "2", "--router", "tcp/127.0.0.1:7000",
                           "--config", "configs/reachpose_sac_bpp.yaml"]  # fmt: skip
    config = load_config(REPO / "configs/reachpose_sac_bpp.yaml", cells[1].overrides(Path("x")))
    assert config.total_steps == 20000 and config.env.action_mode == "next_best_pose"
    with pytest.raises(ValueError, match="unknown mode 'fast'"):
        make_cells("cpu", ["wahba"], ["sac"], ["gpp"], [0], mode="fast")  # type: ignore[arg-type]
    # A task's own policies (policies=None) run in the mode asked for too.
    wahba = make_cells("cpu", ["wahba"], ["ppo"], None, [0], mode="launch")
    assert [(c.policy, c.mode) for c in wahba] == [
        (p, "launch") for p in ("gpp", "gpp_tangent", "bpp_exact", "bpp_exact_old")
    ]


def test_make_cells_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown policy 'bpp'"):
        make_cells("cpu", ["wahba"], ["sac"], ["bpp"], [0])
    with pytest.raises(ValueError, match="unknown preset"):
        make_cells("gpu", ["wahba"], ["sac"], ["gpp"], [0])
    with pytest.raises(ValueError, match="launch cells are Wahba SAC"):
        make_cells("cpu", ["wahba"], ["ppo"], ["gpp"], [0], [0])


def test_cell_state_from_the_directory(tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert cell_state(run, 100) == "fresh"
    run.mkdir()
    (run / "metrics.jsonl").write_text("")
    assert cell_state(run, 100) == "restart"  # a run without a checkpoint starts over
    (run / "checkpoints" / "step_1").mkdir(parents=True)
    (run / "checkpoints" / "step_1" / "state.json").write_text("")
    (run / "checkpoints" / "latest").write_text("step_1")
    assert cell_state(run, 100) == "resume"
    (run / MARKER).write_text(json.dumps({"finished": True, "steps": 100}))
    assert cell_state(run, 100) == "done"
    assert cell_state(run, 200) == "resume"  # a raised budget continues the finished run


def test_config_variables_in_the_environment_are_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("BPP_SEED", "3")
    with pytest.raises(ValueError, match="seed=3"):
        run_cells(make_cells("cpu", ["wahba"], ["sac"], ["gpp"], [0]), tmp_path, REPO)


@pytest.mark.slow
def test_runner_end_to_end_resumes_and_skips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, out = tmp_path / "runs", tmp_path / "results"
    assert main(_args(root, out, TINY)) == 0
    first = capsys.readouterr().out
    assert first.count(": fresh: bpp train") == 2
    table = (out / "cpu.md").read_text()
    assert "(complete)" in table
    assert "| wahba | SAC | GPP | 1/1 |" in table and "| wahba | PPO | GPP | 1/1 |" in table
    png = out / "cpu_wahba.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # Finished runs are skipped: no new leg, the report is rewritten from the directories.
    png.unlink()
    assert main(_args(root, out, TINY)) == 0
    assert capsys.readouterr().out.count("done, skipped") == 2
    assert png.is_file()
    marker = json.loads((root / "cpu" / "wahba-sac-gpp-s0" / MARKER).read_text())
    assert len(marker["legs"]) == 1 and marker["steps"] == 256

    # The spread of a finished run's policy: angles in [0, 180], a share in [0, 1].
    spread = policy_spread(root / "cpu" / "wahba-sac-gpp-s0", problems=64, samples=4)
    assert spread.steps == 256
    angles = [spread.mode_median, spread.mode_p90, spread.sample_to_mode_median]
    assert all(0.0 <= a <= 180.0 for a in angles) and 0.0 <= spread.miss_45 <= 1.0
    assert spread.mode_median <= spread.mode_p90

    # A raised budget resumes the SAC run from its checkpoint to the new end.
    extended = [*_args(root, out, [*TINY, "total_steps=320"]), "--algos", "sac", "--no-report"]
    assert main(extended) == 0
    assert ": resume: bpp train" in capsys.readouterr().out
    marker = json.loads((root / "cpu" / "wahba-sac-gpp-s0" / MARKER).read_text())
    assert [leg["state"] for leg in marker["legs"]] == ["fresh", "resume"]
    assert marker["steps"] == 320 and marker["legs"][1]["command"].endswith("--resume")


@pytest.mark.slow
def test_grid_smoke_runs_the_new_heads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The policies issue 23 added to the Wahba grid, both algorithms, one tiny run each."""
    root, out = tmp_path / "runs", tmp_path / "results"
    args = ["--tasks", "wahba", "--seeds", "0", "--root", str(root), "--out", str(out)]
    args += ["--algos", "sac,ppo", "--policies", "gpp_tangent,bpp_exact,bpp_exact_old"]
    for item in [*TINY, "total_steps=128", "eval_every=64", "checkpoint_every=64"]:
        args += ["--set", item]
    assert main(args) == 0
    assert capsys.readouterr().out.count(": fresh: bpp train") == 6
    table = (out / "cpu.md").read_text()
    for label in ("GPP-tangent", "BPP-exact", "BPP-exact (old defaults)"):
        assert f"| wahba | SAC | {label} | 1/1 |" in table
        assert f"| wahba | PPO | {label} | 1/1 |" in table
    # PPO logs the update's drift: the exact KL for every head, the frame part for BPP.
    rows = [r for r in table.splitlines() if r.startswith("| wahba | PPO |")]
    assert all(r.split("|")[15].strip() != "—" for r in rows), rows
    # The runner records each run's CPU seconds.
    assert all(float(r.split("|")[11]) > 0 for r in rows), rows
    old = load_config(root / "cpu" / "wahba-sac-bpp_exact_old-s0" / "config.yaml")
    assert (old.head.z_bound, old.head.frame, old.head.frame_offset) == (
        "clamp",
        "gram_schmidt",
        0.0,
    )
    tangent = load_config(root / "cpu" / "wahba-ppo-gpp_tangent-s0" / "config.yaml")
    assert tangent.head.kind == "gpp_tangent"


def test_report_only_lists_pending_cells(tmp_path: Path) -> None:
    out = tmp_path / "results"
    args = ["--report", "--tasks", "wahba", "--algos", "sac", "--seeds", "0"]
    assert main([*args, "--root", str(tmp_path / "none"), "--out", str(out)]) == 0
    text = (out / "cpu.md").read_text()
    assert "(PARTIAL)" in text and "Finished runs: 0; planned cells not finished: 4" in text
    assert "- wahba SAC GPP-tangent: seeds 0" in text
    assert "- wahba SAC BPP-exact (old defaults): seeds 0" in text
    assert not list(out.glob("*.png"))


def test_cell_label() -> None:
    assert Cell("cpu", "wahba", "sac", "bpp_exact", 0, "launch").label == (
        "BPP-exact (launch, 2 actors)"
    )


def test_verdict_compares_by_std_bands() -> None:
    assert verdict([-0.2, -0.3], [-4.0, -4.2]) == "better (±1 std bands apart)"
    assert verdict([-4.0, -4.2], [-0.2, -0.3]) == "worse (±1 std bands apart)"
    assert verdict([-1.0, -3.0], [-2.0, -2.5]) == "higher, within noise (bands overlap)"
    assert verdict([-2.0, -2.5], [-1.0, -3.0]) == "lower, within noise (bands overlap)"


def _result(cell: Cell, final_return: float, curve: list[float] | None = None) -> RunResult:
    returns = np.array(curve if curve is not None else [-6.0, final_return])
    steps = 100.0 * np.arange(len(returns))
    evals = {
        "return_mean": returns,
        "success_rate": np.full(len(returns), np.nan),
        "angle_error_deg": np.full(len(returns), 10.0),
    }
    return RunResult(cell, "bpp train", steps, evals, 1.0, 1)


def test_bootstrap_interval_contains_the_mean_and_shrinks_with_more_pairs() -> None:
    mean, low, high = bootstrap_interval([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and low < mean < high and low >= 1.0 and high <= 4.0
    assert bootstrap_interval([1.0, 2.0, 3.0, 4.0]) == (mean, low, high)  # a fixed generator
    wide = bootstrap_interval([0.0, 2.0] * 3)
    narrow = bootstrap_interval([0.0, 2.0] * 30)
    assert narrow[2] - narrow[1] < wide[2] - wide[1]
    assert bootstrap_interval([-1.0, -1.0, -1.0]) == (-1.0, -1.0, -1.0)
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_interval([])


def test_paired_comparisons_pair_seeds_censor_steps_at_the_budget_and_count_collapses() -> None:
    bpp = [Cell("cpu", "wahba", "sac", "bpp_exact", s) for s in range(3)]
    gpp = [Cell("cpu", "wahba", "sac", "gpp", s) for s in range(4)]
    groups = {
        # BPP reaches -1 at step 100 on every seed and ends 0.1 higher.
        bpp[0].group: [_result(c, -0.2, [-6.0, -0.9, -0.2]) for c in bpp],
        # GPP: seeds 0-2 reach it at step 200, seed 3 (unpaired) never; seed 2 never either.
        gpp[0].group: [
            _result(gpp[0], -0.3, [-6.0, -3.0, -0.3]),
            _result(gpp[1], -0.3, [-6.0, -3.0, -0.3]),
            _result(gpp[2], -0.3, [-6.0, -3.0, -2.0]),
            _result(gpp[3], 0.0, [-6.0, 0.0, 0.0]),
        ],
    }
    (p,) = paired(groups)
    assert (p.a, p.b, p.seeds) == ("bpp_exact", "gpp", (0, 1, 2))
    assert p.final[0] == pytest.approx((0.1 + 0.1 + 1.8) / 3)
    # Seed 2's GPP never reached the threshold: it counts as its budget, step 200.
    assert p.steps == (-100.0, -100.0, -100.0) and p.reached == (3, 2)
    text = paired_comparisons(groups)
    assert "| wahba | SAC | BPP-exact − GPP | 3 |" in text
    assert "reaches the threshold sooner" in text
    assert _result(gpp[0], 0.0, [-6.0, -0.5, -2.0, -0.4, -1.6]).collapses == 2


def test_comparisons_put_the_launch_seed_against_the_single_process_band() -> None:
    single = [Cell("cpu", "wahba", "sac", "bpp_exact", s) for s in range(3)]
    launch = Cell("cpu", "wahba", "sac", "bpp_exact", 0, "launch")
    finals = [-0.2, -0.3, -0.4]
    groups = {single[0].group: [_result(c, r) for c, r in zip(single, finals, strict=True)]}
    groups[launch.group] = [_result(launch, -0.25)]
    row = [r for r in comparisons(groups).splitlines() if "launch" in r]
    assert len(row) == 1
    assert "(single process) | 1 vs 3 | +0.05 | higher, within noise" in row[0]
    groups[launch.group] = [_result(launch, -3.0)]
    assert "worse (±1 std bands apart)" in comparisons(groups)


def test_angle_deg_treats_q_and_minus_q_as_one_rotation() -> None:
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0])
    quarter_x = torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
    assert float(angle_deg(quarter_x, identity)) == pytest.approx(90.0, abs=1e-3)
    assert float(angle_deg(-quarter_x, identity)) == pytest.approx(90.0, abs=1e-3)
    assert float(angle_deg(-2.0 * identity, identity)) == pytest.approx(0.0, abs=0.1)


def test_tuning_table_reads_each_variant_from_its_command(tmp_path: Path) -> None:
    from benchmarks.reproduce.tuning import tuning_table, variant

    cell = Cell("cpu", "wahba", "ppo", "gpp", 100)
    run = _result(cell, -0.25)
    cells = make_cells("cpu", ["wahba"], ["ppo"], ["gpp"], [0])
    preset = " ".join(f"--set {s}" for s in cells[0].overrides(Path("x"))[:5])
    run.command = (
        f"bpp train --config configs/wahba_ppo_gpp.yaml {preset} --set total_steps=50000 "
        "--set ppo.log_std_init=-0.5 --set run_id=wahba-ppo-gpp-s100 --set seed=100"
    )
    assert variant(run) == "total_steps=50000 ppo.log_std_init=-0.5"
    run.command = f"bpp train --config configs/wahba_ppo_gpp.yaml {preset} --set seed=1"
    assert variant(run) == "(the shipped config)"
    # A root with no finished run gives the header alone.
    assert tuning_table([tmp_path / "none"]).count("\n") == 2
