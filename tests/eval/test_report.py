"""The report's verdict compares methods on the cells both have, and says when it is partial."""

from __future__ import annotations

from pathlib import Path

from raea.eval.cells import CellKey, CellParams, CellResult, RolloutRecord
from raea.eval.report import write_report
from raea.eval.reproduce.presets import ABLATIONS, METHOD_NOTES, PRESETS
from raea.eval.reproduce.stages import resolve
from raea.sim.base import get_suite


def _cell(method: str, task: str, seed: int, successes: int, n: int = 10, demos: int = 10) -> CellResult:
    params = CellParams(n, (0,), "x", 500, ("corner",), 64)
    recs = tuple(RolloutRecord(0, r, 1_000_000_000 + r, r < successes, 10, "go", 0.1, None) for r in range(n))
    return CellResult(CellKey("metaworld", task, demos, seed, method), params, recs, "run")


def _report(tmp_path: Path, cells: list[CellResult], progress=None, methods=("raea", "bc")) -> str:
    preset = resolve("metaworld", PRESETS["pilot"])
    out = tmp_path / "report"
    path = write_report(
        cells,
        preset,
        spec=get_suite("metaworld"),
        work=tmp_path,
        out=out,
        main_methods=methods,
        ablations=ABLATIONS,
        notes=METHOD_NOTES,
        progress=progress,
    )
    return path.read_text()


def test_verdict_pairs_cells_by_task_and_seed(tmp_path):
    # bc has an extra seed (1) that raea lacks: it must not enter the comparison
    cells = [
        _cell("raea", "drawer-open-v3", 0, 9),
        _cell("bc", "drawer-open-v3", 0, 5),
        _cell("bc", "drawer-open-v3", 1, 0),
    ]
    text = _report(tmp_path, cells)
    line = next(ln for ln in text.splitlines() if ln.startswith("- 10 demos, raea vs bc"))
    assert "1 task×seed cells, seeds 0" in line
    assert "90.0%" in line and "50.0%" in line and "+40.0 points" in line


def test_verdict_judges_the_difference_interval_not_overlapping_rate_intervals(tmp_path):
    # 23/30 vs 15/30 from the same starts: the Wilson intervals overlap ([59-88] and [33-67]) yet the
    # difference's paired interval, [+9.0, +41.9], excludes 0. 16/30 vs 14/30 is no clear difference.
    cells = [
        _cell("raea", "hammer-v3", 0, 23, n=30),
        _cell("bc", "hammer-v3", 0, 15, n=30),
        _cell("raea", "hammer-v3", 0, 16, n=30, demos=25),
        _cell("bc", "hammer-v3", 0, 14, n=30, demos=25),
    ]
    lines = _report(tmp_path, cells).splitlines()
    line10 = next(ln for ln in lines if ln.startswith("- 10 demos, raea vs bc"))
    line25 = next(ln for ln in lines if ln.startswith("- 25 demos, raea vs bc"))
    assert "+26.7 points, paired 95% interval [+9.0, +41.9]" in line10 and line10.endswith("raea better)")
    assert "+6.7 points, paired 95% interval [-4.0, +16.8]" in line25
    assert line25.endswith("no clear difference)")
    # both ran from the same 30 starts; raea succeeded on starts 0-22, bc on 0-14: 8 discordant, all raea's
    assert (
        "from the same 30 starts raea alone succeeded on 8, bc alone on 0 (exact McNemar p = 0.008)" in line10
    )


def test_per_seed_difference_with_two_seeds(tmp_path):
    cells = [
        _cell("raea", "hammer-v3", 0, 8),
        _cell("bc", "hammer-v3", 0, 6),
        _cell("raea", "hammer-v3", 1, 6),
        _cell("bc", "hammer-v3", 1, 6),
    ]
    text = _report(tmp_path, cells)
    assert "per-seed difference +10.0 ± 14.1" in text  # sample std of (+20, 0)


def test_partial_report_says_what_is_left(tmp_path):
    cells = [_cell("raea", "hammer-v3", 0, 8), _cell("bc", "hammer-v3", 0, 6)]
    text = _report(
        tmp_path, cells, {"groups_done": ["seed 0, 10 demos"], "groups_left": ["seed 1, 10 demos"]}
    )
    assert "This report is partial: 1 of 2 groups" in text and "seed 1, 10 demos" in text
    assert "partial" not in _report(tmp_path, cells, {"groups_done": ["a"], "groups_left": []})
    text = _report(tmp_path, cells, {"groups_done": [], "groups_left": ["b"], "partial": ["b, 2 of 10 runs"]})
    assert "(done: none)" in text and "In progress: b, 2 of 10 runs, whose cells are in the tables" in text


def test_observation_ablation_table_shows_each_modality_with_and_without_retrieval(tmp_path):
    cells = [
        _cell(m, "hammer-v3", 0, n)
        for m, n in (("raea", 8), ("bc", 7), ("raea-obs-video", 6), ("bc-obs-video", 9))
    ]
    text = _report(tmp_path, cells)
    section = text.split("## Ablation: observation modalities, with and without retrieval")[1]
    assert all(f"| {m} |" in section for m in ("raea", "bc", "raea-obs-video", "bc-obs-video"))


def test_modality_ablation_table_appears(tmp_path):
    cells = [_cell("raea", "hammer-v3", 0, 8), _cell("raea-query-text", "hammer-v3", 0, 3)]
    text = _report(tmp_path, cells)
    assert "query and instruction modalities (paper Table 2" in text
    assert "| raea-query-text |" in text
    assert f"- `raea-query-text`: {METHOD_NOTES['raea-query-text']}" in text  # the legend
    assert "raea-obs-video`" not in text  # only the methods present
    assert "## Ablation: observation" not in text  # raea and bc alone make no observation ablation
    assert "![Ablation: modality](ablation_modality_10demos.png)" in text  # its bar chart, linked
    assert (tmp_path / "report" / "ablation_modality_10demos.png").stat().st_size > 0
    assert not (tmp_path / "report" / "ablation_observation_10demos.png").exists()
    assert "## Many comparisons" not in text  # one comparison needs no correction


def test_each_ablation_variant_is_compared_with_its_references(tmp_path):
    cells = [
        _cell(m, "hammer-v3", 0, n, n=30)
        for m, n in (
            ("raea", 20),
            ("bc", 21),
            ("raea-obs-video", 10),
            ("bc-obs-video", 22),
            ("raea-no-proprio", 19),
        )
    ]
    text = _report(tmp_path, cells)
    obs = text.split("## Ablation: observation modalities")[1].split("## ")[0]
    assert "- raea-obs-video vs raea (1 task×seed cells, seeds 0)" in obs and "raea-obs-video worse)" in obs
    assert "- bc-obs-video vs bc (" in obs and "- bc vs" not in obs
    assert "- raea-obs-video vs bc-obs-video (" in obs  # with and without retrieval, same observation
    status = text.split("## Ablation: status information")[1].split("## ")[0]
    assert "- raea-no-proprio vs raea (" in status and status.count(" vs raea (") == 1
    # four comparisons: 0.05 / 4 = 0.0125. raea-obs-video lost 10 paired starts against raea (p = 0.002)
    # and 12 against bc-obs-video (p < 0.001); the other two are level (p = 1)
    many = text.split("## Many comparisons")[1].split("## ")[0]
    assert "make 4 comparisons" in many and "p < 0.05 / 4 = 0.0125" in many
    assert "raea-obs-video vs raea, raea-obs-video vs bc-obs-video pass it." in many


def test_the_point_cloud_variants_meet_the_mlp_seeing_the_same(tmp_path):
    """Paper Table 1: RAEA, the retrieval-off network and the MLP baseline, each with and without clouds."""
    methods = ("raea", "bc", "mlp", "raea-obs-pointcloud", "bc-obs-pointcloud", "mlp-obs-pointcloud")
    cells = [_cell(m, "hammer-v3", 0, n, n=30) for m, n in zip(methods, (20, 21, 12, 22, 18, 9), strict=True)]
    obs = _report(tmp_path, cells).split("## Ablation: observation modalities")[1].split("## ")[0]
    assert all(f"| {m} |" in obs for m in methods)
    assert "- mlp-obs-pointcloud vs mlp (" in obs and "- mlp-obs-pointcloud vs raea (" not in obs
    assert "- raea-obs-pointcloud vs mlp-obs-pointcloud (" in obs
    assert "- raea-obs-pointcloud vs bc-obs-pointcloud (" in obs
    assert f"- `mlp-obs-pointcloud`: {METHOD_NOTES['mlp-obs-pointcloud']}" in obs
    # run as main methods (as paper Table 1 is), the same pairs join RAEA's comparisons
    verdict = _report(tmp_path, cells, methods=methods).split("## Does retrieval help here?")[1]
    verdict = verdict.split("## ")[0]
    assert "## Ablation: observation" not in _report(tmp_path, cells, methods=methods)
    assert "- 10 demos, raea vs mlp-obs-pointcloud (" in verdict
    assert "- 10 demos, raea-obs-pointcloud vs mlp-obs-pointcloud (" in verdict
    assert "- 10 demos, mlp-obs-pointcloud vs mlp (" in verdict and "bc vs" not in verdict
    assert verdict.count("- 10 demos, ") == 5 + 4  # raea vs the five others; the four pairs


def test_ablation_table_uses_the_training_seeds_the_variants_have(tmp_path):
    # raea has seeds 0 and 1 (3/10 and 9/10); the variant only seed 0: its table must show raea's seed 0
    cells = [_cell("raea", "hammer-v3", 0, 3), _cell("raea", "hammer-v3", 1, 9)]
    cells.append(_cell("raea-no-proprio", "hammer-v3", 0, 5))
    text = _report(tmp_path, cells)
    status = text.split("## Ablation: status information")[1].split("## ")[0]
    assert "Training seed 0." in status
    row = next(line for line in status.splitlines() if line.startswith("| raea |"))
    assert "30.0 [" in row and "60.0" not in row
    main = next(line for line in text.split("## Ablation")[0].splitlines() if line.startswith("| raea |"))
    assert "60.0 ± 42.4 [" in main  # the main table keeps both seeds


def test_the_share_of_the_robots_own_fragments_is_reported_only_when_a_bank_crosses_robots(tmp_path):
    def cell(method: str, shares: list[float | None]) -> CellResult:
        params = CellParams(len(shares), (0,), "x", 500, ("corner",), 64)
        recs = tuple(
            RolloutRecord(0, r, 1_000_000_000 + r, False, 10, "go", 0.1, None, 0.0, None, s)
            for r, s in enumerate(shares)
        )
        return CellResult(CellKey("metaworld", "hammer-v3", 10, 0, method), params, recs, "run")

    one_robot = [cell("raea", [1.0, 1.0]), cell("bc", [None, None])]
    assert "Which robots" not in _report(tmp_path, one_robot)
    methods = ("raea", "raea-all-robots", "bc")
    assert "Which robots" not in _report(
        tmp_path, [*one_robot, cell("raea-all-robots", [1.0])], None, methods
    )
    text = _report(tmp_path, [*one_robot, cell("raea-all-robots", [0.5, 1.0])], None, methods)
    section = text.split("## Which robots' fragments were retrieved")[1].split("##")[0]
    assert "`raea`: 100.0% of the evaluated robot's own" in section
    assert "`raea-all-robots`: 75.0%" in section and "`bc`" not in section
    back = CellResult.from_dict(cell("raea-all-robots", [0.25]).to_dict())
    assert back.retrieval_own_robot == 0.25
