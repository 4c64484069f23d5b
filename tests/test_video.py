"""``--video N``: episode MP4s through ManiSkill's ``RecordEpisode`` (srdp_bench/evaluation/video.py).

The end-to-end runs use a test protocol of 30 control steps per episode (the expert on the real
coating env), so a recorded episode is 31 frames (the reset state and one per step) and renders in
seconds on Mesa lavapipe. They are skipped only where SAPIEN finds no Vulkan device.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from srdp_bench.eval import EvalConfig, main
from srdp_bench.evaluation.launch import child_args
from srdp_bench.evaluation import video as V
from srdp_bench.evaluation.protocol import Episode

STEPS = 30
PROTO = f"""
version = "test-video-1"
[protocol.paper]
groups = 1
trials = 2
[protocol.paper.task.coating]
max_episode_steps = {STEPS}
seeds = [[901, 902]]
"""


def _has_device() -> bool:
    from srdp_bench.tasks.robots import render_device_available

    return render_device_available()


needs_device = pytest.mark.skipif(not _has_device(), reason="no Vulkan device (scripts/install-vulkan.sh could "
                                                          "not install Mesa lavapipe here): nothing can render")


@pytest.fixture(scope="module")
def proto(tmp_path_factory):
    p = tmp_path_factory.mktemp("proto") / "protocol.toml"
    p.write_text(PROTO)
    return p


def ev(proto, out, *args):
    return main(["--policy", "expert", "--task", "coating", "--quick", "--out", str(out), "--protocol-file",
                 str(proto), "--no-progress", "--no-plots", *args])


def rows_without_wall_time(run_dir):
    out = []
    for line in (Path(run_dir) / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        r.pop("wall_s")
        out.append(r)
    return out


@needs_device
def test_video_writes_a_playable_mp4_and_the_same_rows(proto, tmp_path):
    import imageio

    assert ev(proto, tmp_path / "v", "--video", "1") == 0
    vids = sorted((tmp_path / "v" / "videos").iterdir())
    assert [v.name for v in vids] == ["g0-t0-seed901.mp4"], "only the first planned episode, no temporary left"
    reader = imageio.get_reader(str(vids[0]))
    frames = [f for f in reader]
    meta = reader.get_meta_data()
    reader.close()
    rows = rows_without_wall_time(tmp_path / "v")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert len(frames) == rows[0]["steps"] + 1 > 0, "the reset state and one frame per control step"
    assert frames[0].shape == (512, 512, 3) and frames[-1].std() > 5.0, "the frames show the scene"
    assert meta["fps"] == 20.0                      # the env's control frequency: real time
    # the rows do not depend on the recording
    assert ev(proto, tmp_path / "plain") == 0
    assert rows_without_wall_time(tmp_path / "plain") == rows
    assert not (tmp_path / "plain" / "videos").exists()


def test_video_without_a_render_device_exits_2_before_running(tmp_path):
    """A fresh interpreter with the Vulkan ICDs hidden, as tests/test_robots.py does."""
    env = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "none.json"),
               SRDP_BENCH_CACHE_DIR=str(tmp_path / "cache"),
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-m", "srdp_bench.eval", "--policy", "expert", "--task", "coating",
                          "--quick", "--video", "1", "--out", str(tmp_path / "v"), "--no-progress"],
                         env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stderr[-3000:]
    err = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "--video" in err[0] and "Vulkan" in err[0], out.stderr[-3000:]
    assert not (tmp_path / "v").exists(), "nothing ran, nothing was written"


def test_negative_video_is_a_usage_error(tmp_path, capsys):
    assert main(["--policy", "expert", "--video", "-1", "--out", str(tmp_path / "v")]) == 2
    assert "--video must be >= 0" in capsys.readouterr().err


def test_workers_pass_video_on_to_their_shards():
    args = child_args(EvalConfig(video=2, task="coating"), "expert", Path("runs/x"), "paper", 1)
    assert args[args.index("--video") + 1] == "2"
    assert "--video" not in child_args(EvalConfig(task="coating"), "expert", Path("runs/x"), "paper", 1)


def test_the_first_n_planned_episodes_are_recorded_across_shards_and_resumes():
    plan = [Episode("coating", g, t, 100 + 2 * g + t) for g in range(2) for t in range(2)]
    assert V.episodes_to_record(plan, plan, 3) == plan[:3]
    assert V.episodes_to_record(plan, plan[1::2], 3) == [plan[1]]         # shard 1/2 runs episodes 1 and 3
    assert V.episodes_to_record(plan, plan[2:], 1) == []                  # resumed: episode 0 has its row
    assert V.episodes_to_record(plan, plan, 0) == []
    assert V.video_name(plan[3]) == "g1-t1-seed103.mp4"


def test_publish_never_replaces_a_file(tmp_path):
    final = tmp_path / "g0-t0-seed1.mp4"
    final.write_bytes(b"the user's file")
    (tmp_path / "g0-t0-seed1.2.mp4").write_bytes(b"another one")
    tmp = tmp_path / ".g0-t0-seed1.tmp-1.mp4"
    tmp.write_bytes(b"new video")
    got = V.publish(tmp, final)
    assert got.name == "g0-t0-seed1.3.mp4" and got.read_bytes() == b"new video" and not tmp.exists()
    assert final.read_bytes() == b"the user's file"
    tmp.write_bytes(b"second")
    assert V.publish(tmp, tmp_path / "free.mp4").read_bytes() == b"second"


def test_overlay_shows_stage_force_feed_and_support_force():
    import torch

    info = {"stage": torch.tensor([1]), "force": torch.tensor([12.34]), "feed": torch.tensor([0.0123]),
            "spindle_rpm": torch.tensor([3000.0]), "support_force": torch.tensor([4.56]),
            "stage_done": torch.zeros(1, 3, dtype=torch.bool)}
    lines = V.overlay_lines(info, ("a", "b", "c"), t=1.5)
    assert lines == {"t": "1.50 s", "stage": "2/3 b", "force": "12.3 N", "feed": "12.3 mm/s",
                     "spindle": "3000 rpm", "support force": "4.6 N"}
    assert V.overlay_lines({"stage": torch.tensor([3])}, ("a", "b", "c"))["stage"] == "workflow done"


def test_media_gif_loops_and_fits_its_size_limit():
    import io

    import numpy as np
    from PIL import Image

    from srdp_bench.media import fit_gif, pick

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(40)]
    assert pick(frames, 5)[0] is frames[0] and pick(frames, 5)[-1] is frames[-1] and len(pick(frames, 50)) == 40
    big, n_big, _ = fit_gif(frames, n=40, width=64, frame_ms=50, max_bytes=10**7)
    small, n, width = fit_gif(frames, n=40, width=64, frame_ms=50, max_bytes=len(big) // 2)
    assert len(small) <= len(big) // 2 and n < n_big == 40 and width == 64
    im = Image.open(io.BytesIO(small))
    assert im.n_frames == n and im.info["loop"] == 0 and im.size == (64, 64)
