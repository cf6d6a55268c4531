"""The planner benchmark's summary on a small hand-made results file: every number computed by hand."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import pytest

from bench.planners import _load_done, markdown_table, summarize, summarize_records, wilson_interval, write_summary


def _rec(planner, scene, *, checker_ok, length=0.0, t=1.0, straight=0.25, claimed=None, failure=None,
         error=None, check_failure=None):
    plan = None if error else {
        "scene_id": scene, "planner": planner, "success": checker_ok if claimed is None else claimed,
        "failure": failure, "joint_path": [[0.0] * 7], "planning_time_s": t}
    return {"scene_id": scene, "planner": planner, "seed": 0, "budget_s": 2.0, "margin_m": 0.001,
            "start_distance_m": straight,
            "plan": plan, "error": error,
            "check": {"success": checker_ok, "failure": check_failure, "message": "",
                      "path_length_m": length}}


RECORDS = [
    # planner A: 3 checker successes (lengths 0.2, 0.4, 0.9; straight lines 0.1, 0.2, 0.3), 1 timeout
    _rec("ompl:rrtconnect", "s0", checker_ok=True, length=0.9, t=2.0, straight=0.3),
    _rec("ompl:rrtconnect", "s1", checker_ok=True, length=0.2, t=0.5, straight=0.1),
    _rec("ompl:rrtconnect", "s2", checker_ok=False, t=1.5, straight=0.5, failure="timeout",
         check_failure="not_at_target"),
    _rec("ompl:rrtconnect", "s3", checker_ok=True, length=0.4, t=1.0, straight=0.2),
    # planner B: one claimed success the checker rejects, one planner crash (no plan)
    _rec("mine", "s0", checker_ok=False, claimed=True, length=0.3, t=0.7, check_failure="collision"),
    _rec("mine", "s1", checker_ok=False, error="Traceback ...", check_failure="error"),
]


@pytest.fixture
def results(tmp_path):
    path = tmp_path / "results.jsonl"
    # planner B first in the file: the summary still lists the OMPL baselines first
    lines = [json.dumps(r) for r in RECORDS[4:] + RECORDS[:4]]
    path.write_text("\n".join(lines) + "\n" + '{"scene_id": "s9", "plan', encoding="utf-8")  # truncated tail
    return path


def test_wilson_interval_by_hand():
    # p = 3/4, n = 4, z = 1.959963984540054 (computed to 30 digits with decimal)
    lo, hi = wilson_interval(3, 4)
    assert lo == pytest.approx(0.300641842582401915, abs=1e-12)
    assert hi == pytest.approx(0.954412739190299434, abs=1e-12)
    lo, hi = wilson_interval(0, 2)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.657619772493346908, abs=1e-12)
    lo, hi = wilson_interval(1, 2)
    assert lo == pytest.approx(0.094531205734230730, abs=1e-12)
    assert hi == pytest.approx(0.905468794265769270, abs=1e-12)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_is_exact(results):
    rows = summarize(results)
    assert [r["planner"] for r in rows] == ["ompl:rrtconnect", "mine"]
    a, b = rows

    assert (a["n"], a["successes"], a["claimed_successes"], a["claimed_but_rejected"], a["errors"]) == (4, 3, 3, 0, 0)
    assert a["success_rate"] == 0.75
    assert a["success_ci_low"] == pytest.approx(0.300641842582401915, abs=1e-12)
    assert a["success_ci_high"] == pytest.approx(0.954412739190299434, abs=1e-12)
    # lengths on successes 0.2, 0.4, 0.9: median 0.4; linear quantiles q1 = 0.2 + 0.5*0.2, q3 = 0.4 + 0.5*0.5
    assert a["length_median_m"] == pytest.approx(0.4)
    assert a["length_q1_m"] == pytest.approx(0.3)
    assert a["length_q3_m"] == pytest.approx(0.65)
    assert a["length_iqr_m"] == pytest.approx(0.35)
    # straight lines of the successful scenes 0.1, 0.2, 0.3 -> median 0.2; ratio 0.4 / 0.2
    assert a["straight_median_m"] == pytest.approx(0.2)
    assert a["length_ratio"] == pytest.approx(2.0)
    # times of all attempts 0.5, 1.0, 1.5, 2.0: median 1.25, p95 at rank 2.85 -> 1.5 + 0.85*0.5
    assert a["time_median_s"] == pytest.approx(1.25)
    assert a["time_p95_s"] == pytest.approx(1.925)
    assert a["failures"] == {"timeout": 1}

    assert (b["n"], b["successes"], b["claimed_successes"], b["claimed_but_rejected"], b["errors"]) == (2, 0, 1, 1, 1)
    assert b["success_rate"] == 0.0
    assert b["success_ci_low"] == pytest.approx(0.0, abs=1e-12)
    assert b["success_ci_high"] == pytest.approx(0.657619772493346908, abs=1e-12)
    assert b["length_median_m"] is None and b["length_iqr_m"] is None and b["length_ratio"] is None
    assert b["time_median_s"] == pytest.approx(0.7) and b["time_p95_s"] == pytest.approx(0.7)
    assert b["failures"] == {"error": 1, "rejected:collision": 1}


def test_markdown_table(results):
    table = markdown_table(summarize(results)).splitlines()
    assert len(table) == 4 and table[0].startswith("| planner |")
    # p95 = 1.925 is 1.92499... in binary, so it prints as 1.92
    assert table[2] == ("| ompl:rrtconnect | 4 | 75% [30, 95] | 0.400 [0.300, 0.650] | 2.00 | 1.25 / 1.92 "
                        "| timeout 1 |")
    assert table[3] == "| mine | 2 | 0% [0, 66] | — | — | 0.70 / 0.70 | error 1, rejected:collision 1 |"


def test_a_late_plan_is_a_timeout_timed_by_the_harness():
    """The harness's wall time decides: a checker-accepted plan back after budget + 50 ms is a failure."""
    on_time = {**_rec("p", "s0", checker_ok=True, length=0.3, t=0.1), "plan_wall_s": 2.04, "late": False}
    late = {**_rec("p", "s1", checker_ok=True, length=0.3, t=0.1), "plan_wall_s": 2.06, "late": True}
    (row,) = summarize_records([on_time, late])
    assert (row["successes"], row["claimed_successes"], row["failures"]) == (1, 2, {"timeout": 1})
    assert row["time_median_s"] == pytest.approx(2.05)  # the harness's times, not the planner's 0.1 s


def test_a_planner_that_solves_nothing_still_gets_its_summary_and_plot(tmp_path):
    lines = [json.dumps(_rec("none", f"s{i}", checker_ok=False, failure="timeout")) for i in range(3)]
    lines += [json.dumps(_rec("all", f"s{i}", checker_ok=True, length=0.2)) for i in range(3)]
    (tmp_path / "results.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    rows = write_summary(tmp_path, "zero and full rows")
    assert [r["success_rate"] for r in rows] == [1.0, 0.0]
    assert (tmp_path / "summary.png").stat().st_size > 0 and (tmp_path / "summary.csv").exists()


def test_resume_drops_truncated_line_and_refuses_other_budget(results):
    done = _load_done(results, 2.0, 0, 0.001)
    assert done == {("s0", "ompl:rrtconnect"), ("s1", "ompl:rrtconnect"), ("s2", "ompl:rrtconnect"),
                    ("s3", "ompl:rrtconnect"), ("s0", "mine"), ("s1", "mine")}
    assert results.read_text(encoding="utf-8").count("\n") == 6  # the truncated line is gone
    with pytest.raises(SystemExit):
        _load_done(results, 5.0, 0, 0.001)
    with pytest.raises(SystemExit):  # another margin is another experiment
        _load_done(results, 2.0, 0, 0.002)


def test_planner_specs_carry_options_and_name_what_is_malformed():
    from bench.planners import parse_planners, planner_spec

    specs = parse_planners("ompl:aorrtc, original[restarts=0],augment[restarts=1,smooth=false],auto")
    assert specs == ["ompl:aorrtc", "original[restarts=0]", "augment[restarts=1,smooth=false]", "auto"]
    assert planner_spec(specs[0]) == ("ompl:aorrtc", {})
    assert planner_spec(specs[2]) == ("augment", {"restarts": 1, "smooth": False})
    assert planner_spec("ompl:aorrtc[sampler=x]") == ("ompl:aorrtc", {"sampler": "x"})
    for bad in ("original[restarts=0", "original[restarts]"):
        with pytest.raises(ValueError, match="original"):
            planner_spec(bad)


def test_a_specs_model_is_the_harnesss_option_and_the_rest_goes_to_the_planner():
    from bench.planners import planner_options

    assert planner_options("augment[model=models/actor-v2-pool.pt,restarts=1]") == (
        "augment", {"restarts": 1}, "models/actor-v2-pool.pt")
    assert planner_options("original") == ("original", {}, None)


def test_two_specs_plan_with_their_own_actors_in_one_worker():
    import bench.planners as harness
    from service.sim.world import PLANNING

    root = Path(__file__).resolve().parents[1]
    scene = root / "data" / "scenes-v2" / "train" / "train-0000.json"
    specs = ["original[restarts=0]", "original[restarts=0,model=models/actor-v2-pool.pt]"]
    harness._init_worker(str(scene), specs, PLANNING.margin, str(root / "models" / "actor.pt"), None)
    shipped, other = (harness._context(model=harness._worker["models"][s]).policy() for s in specs)
    assert shipped is not other
    recs = [harness.run_one(str(scene), s, 5.0, 0) for s in specs]
    assert [r["model"] for r in recs] == [str(root / "models" / "actor.pt"), "models/actor-v2-pool.pt"]
    assert all(r["error"] is None for r in recs)


def test_the_harness_refuses_a_model_that_is_not_a_file(capsys, tmp_path):
    from bench.planners import main

    scenes = Path(__file__).resolve().parents[1] / "data" / "scenes-v2" / "train"
    with pytest.raises(SystemExit):
        main(["--scenes", str(scenes), "--planners", "original[model=models/nope.pt]", "--limit", "1",
              "--out", str(tmp_path)])
    assert "models/nope.pt" in capsys.readouterr().err


def test_the_harness_refuses_an_option_a_planner_does_not_take(capsys, tmp_path):
    from bench.planners import main

    scenes = Path(__file__).resolve().parents[1] / "data" / "scenes-v2" / "train"
    with pytest.raises(SystemExit):
        main(["--scenes", str(scenes), "--planners", "original[restart=0]", "--limit", "1", "--out", str(tmp_path)])
    assert "original[restart=0]" in capsys.readouterr().err


def test_the_choice_benchmark_writes_its_files_and_the_hand_prefilter_never_disagrees_with_bullet(tmp_path, capsys):
    from bench.choice import main

    scenes = Path(__file__).parent.parent / "data" / "scenes-v2" / "experience"
    assert main(["--scenes", str(scenes), "--limit", "2", "--out", str(tmp_path)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "choice.jsonl").read_text().splitlines()]
    assert [r["scene_id"] for r in rows] == ["experience-0000", "experience-0001"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n"] == 2 and summary["hand"]["false_flags"] == 0 and summary["hand"]["flagged"] > 0
    assert all(r["total"] >= r["hand"] and r["total"] >= r["dry_run"] > 0 for r in rows)
    assert (tmp_path / "choice.csv").read_text().count("\n") == 3 and (tmp_path / "choice.png").stat().st_size > 0
    assert "| total |" in capsys.readouterr().out


def test_a_pose_action_lands_the_tool_on_the_commanded_pose():
    from bench.transit import pose_action
    from service.agent.observation import GAMMA, LAMBDA, action_to_world
    from service.scene.frames import scene_frame
    from service.scene.geometry import quat_angle
    from service.scene.models import load_scene
    from service.sim.world import PLANNING

    scene = load_scene(str(Path(__file__).parent.parent / "data" / "scenes-v2" / "train" / "train-0000.json"))
    with PLANNING.build(scene) as world:
        frame = scene_frame(scene)
        q = np.asarray(scene.start_joints, float)
        # a turn SLERP(GAMMA) alone would cover only 30 % of, and a 2 cm move
        target = world.fk(q + np.array([0.05, 0.04, -0.03, 0.06, 0.1, -0.08, 0.12]))
        now = world.fk(q)
        assert quat_angle(now.quaternion, target.quaternion) > 0.1
        dp, q_target = action_to_world(frame, pose_action(frame, now, target, GAMMA, LAMBDA))
        ex = world.execute(q, dp, q_target, LAMBDA, GAMMA)
        assert ex.valid
        assert np.linalg.norm(ex.pose.position - target.position) < 1e-3
        assert quat_angle(ex.pose.quaternion, target.quaternion) < 1e-2


def test_the_transit_benchmark_follows_a_planner_path_and_writes_its_files(tmp_path, capsys):
    from bench.transit import FOLLOWERS, SPACING, main

    scenes = Path(__file__).parent.parent / "data" / "scenes-v2" / "train"
    assert main(["--scenes", str(scenes), "--planner", "ompl:rrtconnect", "--limit", "1", "--out", str(tmp_path)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "transit.jsonl").read_text().splitlines()]
    assert [r["follower"] for r in rows] == list(FOLLOWERS)
    by = {r["follower"]: r for r in rows}
    # commanding the planner's own poses, with its postures as IK seeds, retraces its collision-free path
    assert by["poses_posture"]["reached"] and by["poses_posture"]["refused"] == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["n"] == 1 and summary["followers"]["poses_posture"]["reached"] == 1
    assert (tmp_path / "transit.csv").read_text().count("\n") == 5 and (tmp_path / "transit.png").stat().st_size > 0
    assert "| poses_posture | 1 / 1 |" in capsys.readouterr().out


def test_the_pose_follower_commands_every_waypoint_and_poses_a_step_apart():
    from bench.transit import SPACING, TURN, planner_poses
    from service.scene.geometry import quat_angle
    from service.scene.models import load_scene
    from service.sim.world import PLANNING

    scene = load_scene(str(Path(__file__).parent.parent / "data" / "scenes-v2" / "train" / "train-0000.json"))
    with PLANNING.build(scene) as world:
        q0 = np.asarray(scene.start_joints, float)
        path = np.array([q0, q0 + [0.3, 0.1, 0.0, 0.2, 0.0, 0.1, 0.0], q0 + [0.3, 0.3, -0.2, 0.3, 0.4, 0.1, -0.5]])
        poses, configs = planner_poses(world, path)
        for waypoint in path[1:]:
            assert min(np.abs(configs - waypoint).max(axis=1)) < 1e-12
        previous = world.fk(q0)
        for pose in poses:
            # at most one 0.01 rad interpolation step past the thresholds
            assert np.linalg.norm(pose.position - previous.position) < SPACING + 0.01
            assert quat_angle(pose.quaternion, previous.quaternion) < TURN + 0.03
            previous = pose
