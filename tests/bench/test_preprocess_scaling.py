"""Tests for rmd_tf/bench/preprocess_scaling: the projection arithmetic by hand, the flags, and a tiny
run of both preprocessing parts through rmd-bench (real rmd-kitti and rmd-mannequin with COLMAP).

No timing is asserted: only that the table's figures follow from the measured wall times.
"""

import json

import pytest
from absl import flags

from rmd_tf.bench import jobs
from rmd_tf.bench import main as bench
from rmd_tf.bench import preprocess_scaling as scaling
from rmd_tf.bench.preprocess_scaling import ToolRun, Workload, projected_seconds, scaling_rows
from rmd_tf.errors import InputError


def parsed(*argv) -> flags.FlagValues:
    values = flags.FlagValues()
    bench.define_flags(values)
    values(["rmd-bench", *argv])
    return values


def test_projections_by_hand():
    # 10 pairs in 12.5 s by 2 processes: 0.8 pairs/s here, 0.4 per process.
    assert projected_seconds(23_488, 10, 12.5, 2) == pytest.approx(23_488 / 0.8)  # 29,360 s
    assert projected_seconds(23_488, 10, 12.5, 2, workers=100) == pytest.approx(23_488 / 40)  # 587.2 s
    assert projected_seconds(2_463, 1, 30.0, 1, workers=100) == pytest.approx(738.9)
    with pytest.raises(InputError, match="items"):
        projected_seconds(100, 0, 12.5, 1)
    with pytest.raises(InputError, match="wall time"):
        projected_seconds(100, 10, 12.5, 1, workers=0)
    assert scaling.processes(0) == 1 and scaling.processes(3) == 3


def fake_workload(units=4, images=96, items=48):
    return Workload("kitti", "preprocess.kitti", (), units, images, items, "pairs", 23_488, "fake")


def runs(*walls):
    return [ToolRun(w, cpu_seconds=2 * w) for w in walls]


def test_rows_derive_rates_speedup_and_projections_from_the_median_run():
    rows = scaling_rows(fake_workload(), {1: runs(20.0, 30.0, 22.0), 2: runs(12.0, 11.0)})
    one, two = rows
    assert (one["workers"], two["workers"]) == (1, 2)
    assert one["wall_seconds_median"] == 22.0 and two["wall_seconds_median"] == 11.5
    assert one["units_per_second"] == pytest.approx(4 / 22) and two["images_per_second"] == pytest.approx(96 / 11.5)
    assert one["speedup"] == 1.0 and two["speedup"] == pytest.approx(22 / 11.5)
    assert two["speedup_over_workers"] == 1
    # 48 pairs in 11.5 s: 23,488 pairs take 23,488 * 11.5 / 48 s here; on 100 workers at 48 / 11.5 / 2 each.
    assert two["projected_hours_here"] == pytest.approx(23_488 * 11.5 / 48 / 3600)
    assert two["projected_minutes_100_workers"] == pytest.approx(23_488 / (48 / 11.5 / 2 * 100) / 60)
    assert one["rate_low"] == pytest.approx(96 / 30) and one["rate_high"] == pytest.approx(96 / 20)
    assert one["cpu_seconds_median"] == 44.0


def test_fixed_threads_per_unit_reach_every_row_and_the_table_shows_the_cores_kept_busy():
    rows = scaling_rows(fake_workload(), {1: runs(20.0), 2: runs(12.0)}, threads=1)
    assert [r["threads_per_unit"] for r in rows] == [1, 1]
    default = scaling_rows(fake_workload(), {1: runs(20.0)})
    assert default[0]["threads_per_unit"] == scaling.threads_per_unit(1) >= 1
    table = scaling.scaling_table([{**r, "part": "preprocess_kitti", "status": "ok"} for r in rows])
    assert "| kitti | 2 | 1 | 12.0 |" in table and "| 2.00 |" in table  # CPU s = 2 x wall s in `runs`


def test_without_one_worker_the_speedup_is_over_the_first_count():
    zero, two = scaling_rows(fake_workload(), {0: runs(10.0), 2: runs(8.0)})
    assert zero["processes"] == 1 and zero["speedup"] == 1.0
    assert two["speedup"] == pytest.approx(10 / 8) and two["speedup_over_workers"] == 0


def test_the_preprocessing_parts_run_only_when_named(tmp_path):
    defaults = bench.settings_from_flags(parsed(f"--output={tmp_path}/b.json"))
    planned, _ = jobs.plan_jobs(defaults, has_gpu=False)
    assert not {job.part for job in planned} & set(jobs.OPT_IN_PARTS)
    assert defaults.preprocess.preprocess_workers == (1, 2) and defaults.preprocess.kitti_size == (375, 1242)
    named = bench.settings_from_flags(parsed("--parts=preprocess_mc,peaks", "--preprocess_workers=2,1,2"))
    planned, _ = jobs.plan_jobs(named, has_gpu=False)
    assert [job.part for job in planned] == ["peaks", "peaks", "preprocess_mc"]
    assert named.preprocess.preprocess_workers == (2, 1)
    assert jobs.Job.parse("preprocess_mc:-:-:-") == jobs.Job("preprocess_mc")


def test_a_failing_tool_run_names_the_tool_and_its_log(tmp_path):
    workload = Workload("kitti", "preprocess.kitti", (f"--kitti_root={tmp_path}/missing",), 1, 2, 1, "pairs",
                        23_488, "missing")
    with pytest.raises(RuntimeError, match=r"preprocess.kitti --num_workers=0: exit status [1-9].*0/1 units"):
        scaling.run_tool(workload, tmp_path / "out", 0, tmp_path / "logs" / "run.log")
    assert "missing" in (tmp_path / "logs" / "run.log").read_text()


TINY = ["--parts=preprocess_kitti,preprocess_mc", "--preprocess_workers=0,1", "--preprocess_repeats=1",
        "--kitti_drives=1", "--kitti_frames_per_drive=2", "--kitti_distinct_pairs=1", "--kitti_size=192x640",
        "--mc_clips=1", "--mc_views=8", "--mc_distinct_clips=1", "--mc_size=240x320"]


def test_a_tiny_run_of_both_parts_makes_the_table_and_the_projections(tmp_path, capsys):
    output, work = tmp_path / "scaling.json", tmp_path / "work"
    assert bench.main(["rmd-bench"], parsed(*TINY, f"--preprocess_work_dir={work}", f"--output={output}")) == 0
    report = json.loads(output.read_text())
    records = report["records"]
    assert [(r["part"], r["workers"]) for r in records] == [
        ("preprocess_kitti", 0), ("preprocess_kitti", 1), ("preprocess_mc", 0), ("preprocess_mc", 1)]
    expected = {"preprocess_kitti": (1, 4, 2, 23_488), "preprocess_mc": (1, 8, 1, 2_463)}
    for record in records:
        assert record["status"] == "ok"
        units, images, items, paper = expected[record["part"]]
        assert (record["units"], record["images"], record["items"], record["paper_items"]) == (units, images, items,
                                                                                             paper)
        wall = record["wall_seconds_median"]
        assert len(record["wall_seconds"]) == 1 and wall > 0 and record["cpu_seconds_median"] > 0
        assert record["units_per_second"] == pytest.approx(units / wall)
        assert record["images_per_second"] == pytest.approx(images / wall)
        assert record["projected_hours_here"] == pytest.approx(paper * wall / items / 3600)
    for part in expected:
        zero, one = [r for r in records if r["part"] == part]
        assert zero["speedup"] == pytest.approx(one["wall_seconds_median"] / zero["wall_seconds_median"])
        assert one["speedup"] == 1.0 and one["speedup_over_workers"] == 1
    assert report["settings"]["preprocess"]["mc_views"] == 8 and report["device"]["cpu_model"]
    assert "projected_minutes_100_workers" in report["conventions"]["preprocess"]
    printed = capsys.readouterr().out
    assert "| workload | --num_workers | threads/unit | wall s (median) | units/s | images/s | speed-up |" in printed
    assert "| kitti | 0 |" in printed and "| mc | 1 |" in printed
    (kitti_line, mc_line) = report["preprocess_projections"]
    assert report["device"]["cpu_model"] in kitti_line and "100 workers" in kitti_line
    assert "the paper's 2,463 clips of 40 views projected from clips of 8 frames at 240x320" in mc_line
    assert mc_line in printed
    # The workload stays in --preprocess_work_dir, with a log per run.
    assert len(list((work / "preprocess_mc" / "logs").glob("*.log"))) == 2
    assert (work / "preprocess_kitti" / "workload" / "kitti_raw" / "workload.json").is_file()
