"""slamperf synth: KITTI layout, determinism, geometry, conditions, bad arguments."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from evo.tools import file_interface

from slamperf.cli import main
from slamperf.errors import SynthError
from slamperf.kitti import load_image, load_velodyne, open_sequence, read_poses
from slamperf.synth import cli as synth_cli
from slamperf.synth import writer
from slamperf.synth.conditions import Condition
from slamperf.synth.rig import LidarModel, Resolution
from slamperf.synth.sequence import SequenceSim
from slamperf.synth.writer import SynthSpec, synthesize


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """Two sequences of 3 frames, half resolution."""
    out = tmp_path_factory.mktemp("synth")
    synthesize(out, SynthSpec(sequences=2, frames=3, seed=7), progress=False, workers=1)
    return out


@pytest.fixture(scope="module")
def sim() -> SequenceSim:
    return SequenceSim(5, 0, 40, Resolution.HALF, LidarModel(), list(Condition))


def test_sequences_load_through_kitti_reader(small):
    for sid in ("00", "01"):
        seq = open_sequence(small / "sequences" / sid)
        assert len(seq) == 3 and len(seq.image_1) == 3 and len(seq.velodyne) == 3
        assert seq.poses is not None and np.allclose(seq.poses[0], np.eye(4))
        assert seq.calib.baseline == pytest.approx(0.54)
        assert seq.calib.fx == pytest.approx(718.856 / 2)
        assert seq.calib.Tr is not None
        img = load_image(seq.image_0[1])
        assert img.shape == (188, 620) and img.dtype == np.uint8 and img.std() > 10
        pts = load_velodyne(seq.velodyne[1])
        assert len(pts) > 20000
        # HDL-64E field of view: +2° … −24.8° elevation.
        elev = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
        assert elev.max() < 2.2 and elev.min() > -25.2
        assert np.diff(seq.times) == pytest.approx(np.full(2, 0.1))
        traj = file_interface.read_kitti_poses_file(str(seq.poses_path))
        assert traj.num_poses == 3
        np.testing.assert_allclose(traj.poses_se3[2], seq.poses[2], atol=1e-12)
        header = (seq.path / "conditions.csv").read_text().splitlines()[0].split(",")
        assert header == ["frame"] + [c.value for c in Condition]
        meta = json.loads((seq.path / "synth.json").read_text())
        assert meta["spec"]["seed"] == 7 and meta["version"]
    # The two sequences are different streets (both drives start from rest) ...
    a = (small / "sequences/00/image_0/000002.png").read_bytes()
    assert (small / "sequences/01/image_0/000002.png").read_bytes() != a
    # ... and different drives.
    drives = [SequenceSim(7, i, 60, Resolution.HALF, LidarModel(), []).poses for i in (0, 1)]
    assert np.allclose(drives[0][:5], np.eye(4)) and not np.allclose(drives[0], drives[1])


def test_same_arguments_give_identical_files(small, tmp_path):
    # Two worker processes render the same bytes as one (frames have their own seeds).
    again = SynthSpec(sequences=2, frames=3, seed=7)
    synthesize(tmp_path / "again", again, progress=False, workers=2)
    assert _tree_hash(tmp_path / "again") == _tree_hash(small)
    synthesize(tmp_path / "other", SynthSpec(sequences=1, frames=3, seed=8), progress=False)
    a = (small / "sequences/00/image_0/000002.png").read_bytes()
    assert (tmp_path / "other/sequences/00/image_0/000002.png").read_bytes() != a


def test_default_workers_follow_the_cores(monkeypatch):
    monkeypatch.setattr(writer.os, "sched_getaffinity", lambda pid: {0, 1})
    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert writer.default_workers(300) == 2
    assert writer.default_workers(20) == 1  # a pool costs more than it saves
    monkeypatch.setattr(writer.os, "sched_getaffinity", lambda pid: set(range(64)))
    assert writer.default_workers(10_000) == writer.MAX_DEFAULT_WORKERS
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "3")
    assert writer.default_workers(10_000) == 3
    with pytest.raises(SynthError, match="--workers 0"):
        synthesize(Path("unused"), SynthSpec(frames=2), progress=False, workers=0)


def test_data_schema_takes_every_synth_option(tmp_path):
    from slamperf.config import load_config
    from slamperf.errors import ConfigError
    from slamperf.workflow.args import synth_args

    gt = tmp_path / "07.txt"
    gt.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    synth = {"frames": 2, "workers": 2, "trajectory": str(gt), "resolution": "half",
             "preset": "demo", "lidar_azimuth_step": 0.5}  # fmt: skip
    data = load_config({"sequences": ["00"], "synth": synth}, "data")
    args = synth_args({"data": data, "study": {"seed": 0}}).split()
    # Every flag the rule passes is one `slamperf synth` accepts.
    parser = argparse.ArgumentParser()
    synth_cli.register(parser.add_subparsers())
    parsed = parser.parse_args(["synth", "--out", str(tmp_path / "o"), *args])
    assert parsed.workers == 2 and parsed.trajectory == gt
    with pytest.raises(ConfigError, match="synth.workers"):
        load_config({"sequences": ["00"], "synth": {"frames": 2, "workers": 0}}, "data")


def test_lidar_points_land_on_their_surface_in_the_image(sim):
    frame = sim.render(0, pose=np.eye(4))
    rig = sim.rig
    pts = frame.scan.points[:, :3].astype(np.float64)
    cam = (rig.tr @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]  # velodyne → camera 0
    uvw = (rig.calib.P0 @ np.c_[cam, np.ones(len(cam))].T).T
    front = uvw[:, 2] > 1.0
    u = np.rint(uvw[front, 0] / uvw[front, 2]).astype(int)
    v = np.rint(uvw[front, 1] / uvw[front, 2]).astype(int)
    inside = (u >= 0) & (u < rig.width) & (v >= 0) & (v < rig.height)
    assert inside.sum() > 3000
    u, v = u[inside], v[inside]
    ids = frame.scan.ids[front][inside]
    depth_img = frame.view_0.depth[v, u]
    depth_pt = cam[front][inside, 2]
    same_surface = frame.view_0.ids[v, u] == ids
    # Away from silhouettes, the image shows the very polygon the beam hit, at its depth
    # (range noise is 2 cm; the pixel is rounded).
    assert same_surface.mean() > 0.9
    rel = np.abs(depth_img[same_surface] - depth_pt[same_surface]) / depth_pt[same_surface]
    assert np.median(rel) < 0.01 and np.quantile(rel, 0.9) < 0.05


def test_stereo_disparity_is_fx_b_over_z(sim):
    frame = sim.render(0, pose=np.eye(4), strengths={c: 0.0 for c in Condition})
    left, right = frame.view_0.image, frame.view_1.image
    depth = frame.view_0.depth
    fx, b = sim.rig.fx, sim.rig.baseline
    grad = np.abs(cv2.Sobel(left, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(left, cv2.CV_32F, 0, 1))
    half = 6
    rng = np.random.default_rng(0)
    ok, tried = 0, 0
    for _ in range(4000):
        v = int(rng.integers(half, left.shape[0] - half))
        u = int(rng.integers(60, left.shape[1] - half))
        patch_depth = depth[v - half : v + half + 1, u - half : u + half + 1]
        z = depth[v, u]
        if not np.isfinite(patch_depth).all() or np.ptp(patch_depth) > 0.02 * z:
            continue  # not one fronto-parallel-ish surface
        if grad[v - half : v + half + 1, u - half : u + half + 1].mean() < 20:
            continue  # too little texture to match
        d_true = fx * b / z
        if u - d_true - 12 < half:
            continue
        tmpl = left[v - half : v + half + 1, u - half : u + half + 1]
        lo = int(u - d_true - 10)
        strip = right[v - half : v + half + 1, lo - half : int(u - d_true + 10) + half + 1]
        score = cv2.matchTemplate(strip, tmpl, cv2.TM_CCOEFF_NORMED)[0]
        d_found = u - (lo + int(np.argmax(score)))
        tried += 1
        ok += abs(d_found - d_true) <= 1.0
        if tried == 60:
            break
    assert tried >= 30
    assert ok / tried > 0.9


def test_conditions_hurt_orb_features(sim):
    orb = cv2.ORB_create(nfeatures=2000)
    clean = {c: 0.0 for c in Condition}

    def count(**change: float) -> int:
        s = dict(clean)
        s.update({Condition(k): x for k, x in change.items()})
        return len(orb.detect(sim.render(0, pose=np.eye(4), strengths=s).image_0, None))

    base = count()
    assert base > 400  # an ordinary frame is rich in corners
    for name in ("fog", "low_light", "over_exposure", "motion_blur"):
        assert count(**{name: 1.0}) < 0.5 * base, name


def test_trajectory_from_kitti_file(kitti_root, tmp_path):
    gt = kitti_root / "poses" / "07.txt"
    synthesize(tmp_path, SynthSpec(frames=3, sequences=1, trajectory=gt), progress=False)
    poses = read_poses(tmp_path / "poses" / "00.txt")
    ref = read_poses(gt)[:3]
    np.testing.assert_allclose(poses, np.linalg.inv(ref[0]) @ ref, atol=1e-6)


def test_kitti_like_preset_uses_real_lengths(kitti_root):
    plans = writer.plan(SynthSpec(preset=writer.Preset.KITTI_LIKE, poses_dir=kitti_root / "poses"))
    assert [p.frames for p in plans] == list(writer.KITTI_LENGTHS)
    assert plans[4].trajectory == kitti_root / "poses" / "04.txt"
    built_in = writer.plan(SynthSpec(preset=writer.Preset.KITTI_LIKE))
    assert [p.frames for p in built_in] == list(writer.KITTI_LENGTHS)
    assert all(p.trajectory is None for p in built_in)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        (SynthSpec(frames=0), "--frames 0"),
        (SynthSpec(sequences=0), "--sequences 0"),
        (SynthSpec(sequences=12, preset=writer.Preset.KITTI_LIKE), "--sequences 12"),
        (SynthSpec(trajectory=Path("/nonexistent/poses.txt")), "no such file"),
        (SynthSpec(azimuth_step_deg=0.0), "azimuth step"),
    ],
)
def test_bad_arguments_are_refused(spec, message, tmp_path):
    with pytest.raises(SynthError, match=message):
        synthesize(tmp_path, spec, progress=False)
    assert not (tmp_path / "sequences").exists()


def test_unreadable_trajectory_and_unknown_preset(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(SynthError, match="bad.txt"):
        synthesize(tmp_path / "out", SynthSpec(frames=2, trajectory=bad), progress=False)
    assert main(["synth", "--out", str(tmp_path / "o"), "--preset", "huge"]) == 2
    err = capsys.readouterr().err
    assert "--preset 'huge'" in err and "kitti-like" in err


def test_existing_different_sequence_is_refused_same_is_kept(small, tmp_path):
    out = tmp_path / "out"
    synthesize(out, SynthSpec(sequences=1, frames=2, seed=1), progress=False)
    before = (out / "sequences/00/image_0/000000.png").stat().st_mtime_ns
    synthesize(out, SynthSpec(sequences=1, frames=2, seed=1), progress=False)  # resumes: kept
    assert (out / "sequences/00/image_0/000000.png").stat().st_mtime_ns == before
    with pytest.raises(SynthError, match="different synthetic sequence.*seed: 1 there, 2 asked"):
        synthesize(out, SynthSpec(sequences=1, frames=2, seed=2), progress=False)
    foreign = tmp_path / "foreign" / "sequences" / "00"
    foreign.mkdir(parents=True)
    with pytest.raises(SynthError, match="not made by slamperf synth"):
        synthesize(tmp_path / "foreign", SynthSpec(sequences=1, frames=2), progress=False)


def test_interrupted_run_leaves_no_complete_looking_sequence(tmp_path, monkeypatch):
    real = SequenceSim.render

    def crash(self, frame, *args, **kwargs):
        if frame == 2:
            raise KeyboardInterrupt
        return real(self, frame, *args, **kwargs)

    monkeypatch.setattr(SequenceSim, "render", crash)
    with pytest.raises(KeyboardInterrupt):
        synthesize(tmp_path, SynthSpec(sequences=1, frames=4), progress=False)
    assert not (tmp_path / "sequences" / "00").exists()
    assert not (tmp_path / "poses" / "00.txt").exists()
    assert list((tmp_path / "sequences").iterdir()) == []
    monkeypatch.setattr(SequenceSim, "render", real)
    synthesize(tmp_path, SynthSpec(sequences=1, frames=4), progress=False)
    assert len(open_sequence(tmp_path / "sequences" / "00")) == 4


def test_cli_writes_sequences_and_preview(tmp_path):
    rc = main(["synth", "--out", str(tmp_path), "--sequences", "1", "--frames", "2",
               "--seed", "3", "--preview", "--no-progress"])  # fmt: skip
    assert rc == 0
    sheet = cv2.imread(str(tmp_path / "preview" / "00.png"))
    assert sheet is not None and sheet.shape[0] > 400 and sheet.std() > 10
    assert (tmp_path / "preview" / "00.pdf").stat().st_size > 1000


def test_schedule_covers_conditions_with_seeded_strengths():
    from slamperf.synth.conditions import frame_strengths, schedule

    order = writer.condition_order(0, 0, 2000)
    events = schedule(2000, np.random.default_rng(0), order)
    assert {e.condition for e in events} == set(Condition)
    assert all(0.4 <= e.strength <= 1.0 and e.start >= 30 for e in events)
    assert all(a.end <= b.start for a, b in zip(events, events[1:], strict=False))
    fog = next(e for e in events if e.condition is Condition.FOG)
    s = frame_strengths(events, 2000)[Condition.FOG]
    assert s[(fog.start + fog.end) // 2] == pytest.approx(fog.strength)
    assert s[fog.start - 1] == 0.0 and s[fog.end] == 0.0
    # Another seed, another schedule; the same seed, the same one.
    assert schedule(2000, np.random.default_rng(1), order) != events
    assert schedule(2000, np.random.default_rng(0), order) == events


def test_world_stretches_remove_structure():
    from slamperf.synth import trajectory
    from slamperf.synth.conditions import Stretch
    from slamperf.synth.textures import Material
    from slamperf.synth.world import build_world

    poses = trajectory.procedural(400, np.random.default_rng(3))
    s = trajectory.arclength(poses)
    zero = np.zeros(len(poses))
    stretch = [Stretch(Condition.LIDAR_OPEN_FIELD, 100.0, 200.0, 1.0)]
    plain = build_world(poses, s, [], zero, np.random.default_rng(0))
    field = build_world(poses, s, stretch, zero, np.random.default_rng(0))

    def structure_near(world, s0, s1) -> int:
        pts = np.stack([world.path.at(x)[0] for x in np.arange(s0, s1, 4.0)])
        c = world.static.verts.mean(axis=1)
        d = np.min(np.linalg.norm(c[:, None, [0, 2]] - pts[None, :, [0, 2]], axis=2), axis=1)
        built = ~np.isin(world.static.material, [Material.ROAD, Material.GRASS])
        return int((built & (d < 20)).sum())

    assert structure_near(plain, 130, 170) > 50
    assert structure_near(field, 130, 170) == 0


def test_every_demo_sequence_gets_a_lidar_stretch_and_camera_conditions():
    from slamperf.synth.conditions import IMAGE_ONLY, LIDAR_CONDITIONS

    frames = writer.DEMO_FRAMES
    for seed in (0, 1, 2):
        for index in range(3):
            order = writer.condition_order(seed, index, frames)
            sim = SequenceSim(seed, index, frames, Resolution.HALF, LidarModel(), order)
            kinds = [e.condition for e in sim.events]
            assert any(c in LIDAR_CONDITIONS for c in kinds), (seed, index, kinds)
            camera = {c for c in kinds if c not in LIDAR_CONDITIONS}
            assert len(camera) >= 4, (seed, index, kinds)
            # Events never share frames; only image conditions share a lidar stretch's road.
            ev = sorted(sim.events, key=lambda e: e.start)
            assert all(a.end <= b.start for a, b in zip(ev, ev[1:], strict=False))
            lidar = np.maximum(sim.strengths[Condition.LIDAR_CORRIDOR],
                               sim.strengths[Condition.LIDAR_OPEN_FIELD])  # fmt: skip
            for e in sim.events:
                if e.condition not in LIDAR_CONDITIONS | IMAGE_ONLY:
                    assert lidar[e.start : e.end].max() == 0.0, (seed, index, e)
            # The car keeps moving wherever its lidar is in a stretch (no stop to start from).
            speed = np.linalg.norm(np.diff(sim.poses[:, :3, 3], axis=0), axis=1) / 0.1
            assert speed[lidar[:-1] > 0].min() > 1.0


def test_scan_alone_is_the_rendered_scan(sim):
    np.testing.assert_array_equal(sim.scan(7).points, sim.render(7).scan.points)


def _kiss_icp_errors(sim: SequenceSim) -> np.ndarray:
    """(N-1,) translational error (m) of the real KISS-ICP's frame-to-frame motion, with the
    project's kiss-icp settings, on the scans of ``sim`` (rendered in memory)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from slamperf.slam.settings import KissIcpOptions

    opts = KissIcpOptions()
    config = KISSConfig()
    config.data.deskew = False
    config.data.max_range, config.data.min_range = opts.max_range, opts.min_range
    config.mapping.voxel_size = opts.voxel_size
    config.mapping.max_points_per_voxel = opts.max_points_per_voxel
    odometry = KissICP(config)
    poses = []
    for f in range(sim.n_frames):
        points = sim.scan(f).points[:, :3].astype(np.float64)
        odometry.register_frame(points, np.zeros(len(points)))
        poses.append(np.array(odometry.last_pose))
    tr = sim.rig.tr
    est = tr @ np.stack(poses) @ np.linalg.inv(tr)
    rel_e = np.linalg.inv(est[:-1]) @ est[1:]
    rel_g = np.linalg.inv(sim.poses[:-1]) @ sim.poses[1:]
    return np.linalg.norm((np.linalg.inv(rel_g) @ rel_e)[:, :3, 3], axis=1)


#: Frames KISS-ICP may take to re-lock once the car is out of a lidar stretch's reach.
AFTER_FRAMES = 15


@pytest.mark.slow
def test_lidar_stretch_degrades_kiss_icp_there_and_not_after():
    """A demo sequence's corridor: KISS-ICP's error is many times its ordinary-street error
    while the car is in it, and back to ordinary soon after the car drives out."""
    frames = writer.DEMO_FRAMES
    sim = SequenceSim(0, 0, frames, Resolution.HALF, LidarModel(),
                      writer.condition_order(0, 0, frames))  # fmt: skip
    assert any(e.condition is Condition.LIDAR_CORRIDOR for e in sim.events)
    err = _kiss_icp_errors(sim)
    lidar = np.maximum(sim.strengths[Condition.LIDAR_CORRIDOR], sim.strengths[
        Condition.LIDAR_OPEN_FIELD])[:-1]  # fmt: skip
    frame = np.arange(len(err))
    clean = (lidar == 0) & (frame >= 30)  # after KISS-ICP's start from rest
    hard = lidar >= 0.5
    out = int(np.flatnonzero(lidar > 0).max()) + 1  # first frame out of the stretch's reach
    after = frame >= out + AFTER_FRAMES
    assert hard.sum() > 50 and clean.sum() > 50 and after.sum() >= 10
    assert np.median(err[hard]) > 5 * np.median(err[clean])
    assert np.median(err[after]) < 2 * np.median(err[clean])


def test_clean_preset_is_the_demo_drive_with_no_condition(tmp_path):
    """The control: the same street and sensors, every condition column zero."""
    demo, clean = tmp_path / "demo", tmp_path / "clean"
    synthesize(demo, SynthSpec(sequences=1, frames=120, seed=3), progress=False, workers=1)
    spec = SynthSpec(sequences=1, frames=120, seed=3, preset=writer.Preset.CLEAN)
    synthesize(clean, spec, progress=False, workers=1)
    assert read_poses(clean / "poses/00.txt").shape == (120, 4, 4)
    rows = np.loadtxt(clean / "sequences/00/conditions.csv", delimiter=",", skiprows=1)
    assert rows.shape[0] == 120 and not rows[:, 1:].any()
    demo_rows = np.loadtxt(demo / "sequences/00/conditions.csv", delimiter=",", skiprows=1)
    assert demo_rows[:, 1:].any()  # the demo preset does put conditions on this drive
