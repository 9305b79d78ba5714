"""Synthetic revisit world: determinism, KITTI round trip, loop truth, stereo/LiDAR exactness."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import shared_path

from slam.datasets.base import DatasetError
from slam.datasets.factory import load_sequence
from slam.datasets.synthetic import (
    SyntheticConfig,
    load_synthetic,
    make_sequence,
    synth_command,
)
from slam.datasets.synthetic.render import GROUND, SKY, WALL, cast, render_camera
from slam.datasets.synthetic.trajectory import (
    PHASE_CIRCUIT,
    PHASE_OPPOSITE,
    PHASE_SAME,
    PHASE_UTURN,
)
from slam.trajectory import read_kitti_poses

SMALL = {"n_frames": 360, "revisit_after_s": 20.0, "loop_min_gap_s": 15.0, "width": 640,
         "height": 192, "lidar_azimuth_steps": 900}


@pytest.fixture(scope="module")
def small():
    return make_sequence(seed=0, **SMALL)


def _yaw_of(poses):
    z = poses[:, :3, 2]
    return np.arctan2(z[:, 0], z[:, 2])


def test_route_policy_default_revisits_same_and_opposite():
    seq = make_sequence(n_frames=600, seed=0)  # no rendering: poses and loops only
    ph, gt, loops = seq.phases, seq.gt_poses, seq.loop_matrix
    circuit = seq.drive.circuit_frames
    assert 400 < circuit < 480
    assert (ph[:circuit] == PHASE_CIRCUIT).all()
    assert (ph == PHASE_SAME).sum() >= 100 and (ph == PHASE_OPPOSITE).sum() >= 30
    assert (ph == PHASE_UTURN).sum() > 0
    step = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    assert step.max() <= 0.9 + 1e-6 and step.min() > 0.2  # 2..9 m/s at 10 Hz
    assert np.abs(gt[:, 1, 3]).max() < 1e-9  # level road: camera height constant
    assert np.abs(np.diff(np.unwrap(_yaw_of(gt)))).max() < np.radians(7)  # smooth yaw
    # every same-direction revisit frame lies on the first lap's path (same lane, same heading)
    pos, yaw = gt[:, :3, 3], np.unwrap(_yaw_of(gt))
    for i in np.nonzero(ph == PHASE_SAME)[0]:
        d = np.linalg.norm(pos[:circuit] - pos[i], axis=1)
        j = int(np.argmin(d))
        assert d[j] < 0.5 and i - j >= 400
        assert abs(np.angle(np.exp(1j * (yaw[i] - yaw[j])))) < np.radians(3)
        assert loops[i, j] == 1
    assert not loops[ph == PHASE_OPPOSITE].any()  # opposite direction: no loop
    assert not loops[:400].any()  # nothing inside the 40 s non-search window
    assert np.array_equal(loops, np.tril(loops, -400))


def test_loop_matrix_matches_an_independent_definition():
    seq = make_sequence(**SMALL, seed=2)
    gt, loops = seq.gt_poses, seq.loop_matrix
    c = seq.config
    pos, z = gt[:, :3, 3], gt[:, :3, 2]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    ang = np.degrees(np.arccos(np.clip(z @ z.T, -1, 1)))
    gap = np.subtract.outer(np.arange(len(gt)), np.arange(len(gt)))
    want = (dist <= c.loop_max_distance_m) & (ang <= c.loop_max_angle_deg) & \
        (gap >= c.loop_min_gap_s * c.fps)
    assert np.array_equal(loops.astype(bool), want)
    assert want.any(axis=1).sum() >= 50


def test_determinism_per_seed(small):
    again = make_sequence(seed=0, **SMALL)
    other = make_sequence(seed=1, **SMALL)
    for i in (0, 150, 330):
        a, b = small[i], again[i]
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
        assert np.array_equal(a.lidar, b.lidar)
        assert np.abs(a.left.astype(int) - other[i].left.astype(int)).mean() > 10
    assert np.array_equal(small.gt_poses, again.gt_poses)
    assert not np.allclose(small.gt_poses, other.gt_poses)


def test_stereo_images_agree_with_true_disparity(small):
    fx, b = small.calibration.fx, small.calibration.baseline_m
    for i in (20, 200, 340):
        (left, right), (dl, dr) = small.render_views(i)
        h, w = left.shape
        v, u = np.mgrid[0:h, 0:w]
        ok = np.isfinite(dl) & (dl > 3) & (dl < 60)
        ur = u - fx * b / np.where(ok, dl, 1.0)  # where the left pixel's point is in the right
        ok &= (ur > 1) & (ur < w - 2)
        # smooth-depth pixels only (not at an occlusion edge)
        dfin = np.where(np.isfinite(dl), dl, 1e6)
        grad = np.maximum(np.abs(np.diff(dfin, axis=1, append=1e6)),
                          np.abs(np.diff(dfin, axis=0, append=1e6)))
        ok &= grad < 0.05 * dfin
        map_x, map_y = ur.astype(np.float32), v.astype(np.float32)
        dr_at = cv2.remap(np.where(np.isfinite(dr), dr, 1e6).astype(np.float32), map_x, map_y,
                          cv2.INTER_LINEAR)
        assert np.isinf(dl).any()  # some sky
        same = ok & (np.abs(dr_at - dl) < 0.02 * dl)  # visible in both views
        assert same.sum() > 0.5 * ok.sum() > 10000
        err = np.abs(cv2.remap(right, map_x, map_y, cv2.INTER_LINEAR) - left)[same]
        assert np.median(err) < 1.5 and np.percentile(err, 90) < 6.0


def test_depth_is_exact_on_known_geometry(small):
    """Ground pixels: Z = h * fy / (v - cy) exactly; walls: the hit point lies on a box face."""
    K = small.calibration.K
    xy, yaw = small.drive.xy[100], float(small.drive.yaw[100])
    _, depth = render_camera(small.world, xy, yaw, small.config.camera_height_m, K, (640, 192))
    fwd, right = np.array([np.cos(yaw), np.sin(yaw)]), np.array([np.sin(yaw), -np.cos(yaw)])
    dirs = fwd[None] + ((np.arange(640) - K[0, 2]) / K[0, 0])[:, None] * right[None]
    c = cast(small.world, xy, small.config.camera_height_m, dirs,
             (np.arange(192) - K[1, 2]) / K[1, 1], 400.0, K[0, 0], K[1, 1])
    v = np.arange(192)[:, None].repeat(640, 1)
    g = c.surface == GROUND
    assert g.sum() > 10000 and (c.surface == WALL).sum() > 10000
    assert np.array_equal(np.isinf(depth), c.surface == SKY)
    expect = small.config.camera_height_m * K[1, 1] / (v[g] - K[1, 2])
    assert np.allclose(depth[g], expect, rtol=1e-9)
    w = c.surface == WALL
    p, bx = c.xyz[w], small.world.boxes[c.box[w]]
    to_face = np.min(np.abs(np.stack([p[:, 0] - bx[:, 0], p[:, 0] - bx[:, 2], p[:, 1] - bx[:, 1],
                                      p[:, 1] - bx[:, 3]], 1)), axis=1)
    assert to_face.max() < 1e-6
    assert ((p[:, 2] >= bx[:, 4] - 1e-6) & (p[:, 2] <= bx[:, 5] + 1e-6)).all()


def _box_distance(p, boxes):
    """Unsigned distance from points (P,3) to the surface of boxes (B,6) and the ground."""
    lo, hi = boxes[None, :, [0, 1, 4]], boxes[None, :, [2, 3, 5]]
    q = p[:, None, :]
    out = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0), axis=2)
    inside = np.min(np.minimum(q - lo, hi - q), axis=2)
    d = np.where(out > 0, out, np.abs(inside))
    return np.minimum(d.min(axis=1), np.abs(p[:, 2]))


def _first_hit_free(origin, p, boxes):
    """True where the segment origin -> 0.98 p (3-D) meets no box and stays above ground."""
    d = (p - origin) * 0.98
    lo, hi = boxes[None, :, [0, 1, 4]], boxes[None, :, [2, 3, 5]]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)[:, None, :]
        t0, t1 = (lo - origin) * inv, (hi - origin) * inv
    tin = np.minimum(t0, t1).max(axis=2)
    tout = np.maximum(t0, t1).min(axis=2)
    blocked = (tin < tout) & (tout > 0) & (tin < 1)
    return ~blocked.any(axis=1) & (origin[2] + d[:, 2] > 0)


def test_lidar_points_lie_on_first_surfaces(small):
    T_cl = small.calibration.T_cam_lidar
    for i in (10, 250):
        pts = small.render_scan(i)
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 30000
        assert np.linalg.norm(pts[:, :3], axis=1).max() <= 80.0 + 1e-3
        assert (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
        T_map_lidar = small.T_map_world @ small.gt_poses[i] @ T_cl
        sub = pts[np.random.default_rng(0).choice(len(pts), 3000, replace=False), :3]
        pm = sub.astype(np.float64) @ T_map_lidar[:3, :3].T + T_map_lidar[:3, 3]
        assert _box_distance(pm, small.world.boxes).max() < 0.01
        origin = T_map_lidar[:3, 3]
        assert _first_hit_free(origin, pm, small.world.boxes).mean() > 0.995


def test_lidar_projects_onto_camera_depth(small):
    K, T_cl = small.calibration.K, small.calibration.T_cam_lidar
    i = 120
    pts = small.render_scan(i)[:, :3].astype(np.float64)
    pc = pts @ T_cl[:3, :3].T + T_cl[:3, 3]
    pc = pc[pc[:, 2] > 2.0]
    uv = pc @ K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    inside = (u > 1) & (u < 638) & (v > 1) & (v < 190)
    _, (depth, _) = small.render_views(i)
    d = cv2.remap(np.where(np.isfinite(depth), depth, 1e6).astype(np.float32),
                  u[inside].astype(np.float32)[:, None], v[inside].astype(np.float32)[:, None],
                  cv2.INTER_LINEAR)[:, 0]
    rel = np.abs(d - pc[inside, 2]) / pc[inside, 2]
    assert inside.sum() > 5000
    assert np.median(rel) < 1e-3 and np.mean(rel < 0.01) > 0.9


def test_texture_has_corner_structure(small):
    fast = cv2.FastFeatureDetector_create(threshold=20)
    orb = cv2.ORB_create(nfeatures=2000)
    for i in range(0, len(small), 60):
        img = small[i].left
        assert len(fast.detect(img)) >= 300
        assert len(orb.detect(img)) >= 300
        assert 60 < img.mean() < 200 and img.std() > 25


def test_kitti_layout_round_trip(synthetic_kitti):
    seq = load_sequence("kitti", synthetic_kitti, sequence="00")


    meta = json.loads((synthetic_kitti / "sequences/00/synthetic.json").read_text())
    orig = load_synthetic(".", **{k: v for k, v in meta["config"].items()})
    assert len(seq) == len(orig)
    assert np.allclose(seq.gt_poses, orig.gt_poses, atol=1e-12)
    assert np.allclose(read_kitti_poses(synthetic_kitti / "poses/00.txt"), orig.gt_poses,
                       atol=1e-12)
    cal = seq.calibration
    assert np.allclose(cal.K, orig.calibration.K) and cal.image_size == (640, 192)
    assert abs(cal.baseline_m - 0.54) < 1e-9
    assert np.allclose(cal.T_cam_lidar, orig.calibration.T_cam_lidar, atol=1e-12)
    assert seq.fps == pytest.approx(10.0)
    loops = np.load(synthetic_kitti / "loops/00.npy")
    assert loops.dtype == np.uint8 and np.array_equal(loops, orig.loop_matrix)
    for i in (0, len(seq) - 1):
        a, b = seq[i], orig[i]
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
        assert np.array_equal(a.lidar, b.lidar)
    text = (synthetic_kitti / "sequences/00/calib.txt").read_text().splitlines()
    assert [ln.split(":")[0] for ln in text] == ["P0", "P1", "P2", "P3", "Tr"]


def test_photo_dir_posters():
    photos = shared_path("vpr_corridor", "ref")
    plain = make_sequence(seed=4, **SMALL)
    with_photos = make_sequence(seed=4, photo_dir=photos, **SMALL)
    assert np.array_equal(plain.gt_poses, with_photos.gt_poses)
    # the photo crops change facades somewhere along the route
    diffs = [np.abs(plain[i].left.astype(int) - with_photos[i].left.astype(int)).max()
             for i in range(0, 360, 45)]
    assert max(diffs) > 50


def test_bad_input_is_named(tmp_path):
    with pytest.raises(ValueError, match="loop_min_gap_s"):
        SyntheticConfig(revisit_after_s=20.0, loop_min_gap_s=30.0)
    with pytest.raises(DatasetError, match="photo_dir"):
        make_sequence(n_frames=10, photo_dir=tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no images"):
        make_sequence(n_frames=10, photo_dir=tmp_path / "empty")
    with pytest.raises(DatasetError, match="synthetic"):
        load_sequence("synthetic", tmp_path / "nope.yaml")
    cfg = tmp_path / "s.yaml"
    cfg.write_text("n_frames: 20\nbogus: 1\n")
    with pytest.raises(DatasetError, match="bogus"):
        load_sequence("synthetic", cfg)
    cfg.write_text("n_frames: 20\nseed: 3\nrevisit_after_s: 20\nloop_min_gap_s: 15\n")
    seq = load_sequence("synthetic", cfg, lidar=False)
    assert len(seq) == 20 and seq.config.seed == 3 and seq[0].lidar is None


def test_synth_command_writes_and_summarises(tmp_path, capsys):
    out = synth_command(tmp_path / "w", frames=12, seed=5, width=160, height=64, lidar=False)
    text = capsys.readouterr().out
    assert "12 frames" in text and "loop query frames" in text
    seq = load_sequence("kitti", out, sequence="00")
    assert len(seq) == 12 and seq[11].left.shape == (64, 160) and seq[0].lidar is None
    assert not (out / "sequences/00/velodyne").exists()


@pytest.fixture(scope="module")
def covisibility_seed0():
    from slam.datasets.synthetic.covisibility import Covisibility

    seq = make_sequence(n_frames=600, seed=0, lidar=False)
    return seq, Covisibility(seq)


def test_covisible_fraction_follows_the_geometry(covisibility_seed0):
    """A frame sees itself; on a straight stretch the camera behind sees more of the one
    ahead's view than the reverse (the front camera has passed the sides); every GT loop
    (6 m, 40 deg) is co-visible, so the co-visible truth only adds pairs."""
    from slam.datasets.synthetic.covisibility import COVISIBLE_FRACTION

    seq, cov = covisibility_seed0
    assert cov.fraction(100, 100) >= 0.95
    for i in (50, 200):
        assert cov.fraction(i + 1, i) >= 0.85
        assert cov.fraction(i + 1, i) > cov.fraction(i, i + 1)
    pairs = np.argwhere(seq.loop_matrix > 0)[::10]
    assert len(pairs) > 50
    assert min(cov.fraction(int(q), int(m)) for q, m in pairs) >= COVISIBLE_FRACTION


def test_covisibility_tells_a_look_alike_from_a_view_of_the_same_walls(covisibility_seed0):
    """Two detections the GT rule calls false on this world (benchmarks/detector_splits.py):
    578 -> 117 matched a zebra crossing at another junction and shares no surface; 576 -> 28
    is 24 m away at 90 deg, looking at the same facades."""
    seq, cov = covisibility_seed0
    assert seq.loop_matrix[578, 117] == 0 and seq.loop_matrix[576, 28] == 0
    assert cov.fraction(578, 117) == 0.0
    assert cov.covisible(576, 28)
    with pytest.raises(IndexError, match="outside"):
        cov.fraction(600, 0)


def test_covisibility_rejects_a_bad_scale(covisibility_seed0):
    from slam.datasets.synthetic.covisibility import Covisibility

    with pytest.raises(ValueError, match="scale"):
        Covisibility(covisibility_seed0[0], scale=0.0)


def test_covisibility_from_a_written_world(synthetic_kitti, tmp_path):
    """`fildslam loops` rebuilds the world from its synthetic.json; a folder that is no
    synthetic world gives None, a broken config or a loop file of another world is named."""
    import shutil

    from slam.datasets.synthetic.covisibility import from_layout

    cov = from_layout(synthetic_kitti, "00")
    assert cov is not None and cov.fraction(200, 200) >= 0.95
    assert from_layout(tmp_path, "00") is None
    root = tmp_path / "world"
    (root / "sequences" / "00").mkdir(parents=True)
    (root / "loops").mkdir()
    meta = root / "sequences" / "00" / "synthetic.json"
    shutil.copy(synthetic_kitti / "sequences" / "00" / "synthetic.json", meta)
    loops = np.load(synthetic_kitti / "loops" / "00.npy")
    np.save(root / "loops" / "00.npy", loops)
    assert from_layout(root, "00") is not None
    loops[-1, 0] = 1 - loops[-1, 0]
    np.save(root / "loops" / "00.npy", loops)
    with pytest.raises(DatasetError, match="00.npy.*differs"):
        from_layout(root, "00")
    meta.write_text('{"config": {"n_frames": -1}}')
    with pytest.raises(DatasetError, match="synthetic.json.*config"):
        from_layout(root, "00")


def test_offset_world_right_images_resamples_a_written_world_in_place(tmp_path):
    """The benchmarks' offset towns: a `fildslam synth` world's right images, resampled in
    place, equal `offset_right_images` of the originals; a folder without them is an error."""
    import contextlib
    import io

    from slam.datasets.synthetic.rig_offset import offset_right_images, offset_world_right_images
    from slam.datasets.synthetic.write import synth_command

    with contextlib.redirect_stdout(io.StringIO()):
        synth_command(tmp_path / "w", frames=4, seed=3, lidar=False, progress=False,
                      width=160, height=64)
    K = load_sequence("kitti", tmp_path / "w", sequence="00").calibration.K
    files = sorted((tmp_path / "w" / "sequences" / "00" / "image_1").glob("*.png"))
    before = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
    offset_world_right_images(tmp_path / "w", K)
    after = [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]
    assert len(files) == 4
    assert all(np.array_equal(a, r) for a, r in zip(after, offset_right_images(before, K),
                                                    strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(after, before, strict=True))
    with pytest.raises(FileNotFoundError, match="image_1"):
        offset_world_right_images(tmp_path / "empty", K)


def test_offset_right_images_moves_points_as_the_rig_model_says():
    """A blob at (u, v) of an ideal right image lands where the VO's offset model puts it:
    u + c0 + c1 (u - cx) / fx + c2 (v - cy) / fy, and with the roll c2 on the row
    v - c2 (u - cx) / fx; a 4-term offset is an error."""
    from slam.datasets.synthetic.rig_offset import offset_right_images

    K = np.array([[300.0, 0, 320], [0, 300.0, 96], [0, 0, 1]])
    img = np.zeros((192, 640), np.float32)
    u, v = 500.0, 30.0
    yy, xx = np.mgrid[:192, :640]
    img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 2.0 ** 2))
    for c in ((1.0, 1.0), (1.0, 1.0, 2.0), (0.0, 0.0, -2.0)):  # first order in c2
        out = offset_right_images([img], K, c)[0]
        w = out / out.sum()
        got = np.array([(w * xx).sum(), (w * yy).sum()])
        c2 = c[2] if len(c) > 2 else 0.0
        want = np.array([u + c[0] + c[1] * (u - 320) / 300 + c2 * (v - 96) / 300,
                         v - c2 * (u - 320) / 300])
        np.testing.assert_allclose(got, want, atol=0.1, err_msg=str(c))  # 2nd order: < 0.08
    with pytest.raises(ValueError, match="rig offset"):
        offset_right_images([img], K, (0.0, 0.0, 0.0, 1.0))


def test_write_offset_world_renders_once_and_redoes_a_different_or_unfinished_one(tmp_path):
    """The benchmarks' offset towns: the right images are `offset_right_images` of the clean
    render; the same call reuses the world, another offset (or a world without the record of
    a finished one) renders it again."""
    from slam.datasets.synthetic.rig_offset import offset_right_images, write_offset_world

    small = {"lidar": False, "width": 160, "height": 64}
    clean = write_offset_world(tmp_path / "clean", 3, 4, None, **small)
    shifted = write_offset_world(tmp_path / "w", 3, 4, (1.0, 1.0), **small)
    K = load_sequence("kitti", clean, sequence="00").calibration.K

    def rights(root):
        files = sorted((root / "sequences" / "00" / "image_1").glob("*.png"))
        return files, [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]

    files, imgs = rights(shifted)
    assert len(files) == 4 and all(np.array_equal(a, b) for a, b in zip(
        imgs, offset_right_images(rights(clean)[1], K), strict=True))
    mtimes = [f.stat().st_mtime_ns for f in files]
    write_offset_world(tmp_path / "w", 3, 4, (1.0, 1.0), **small)
    assert [f.stat().st_mtime_ns for f in files] == mtimes  # reused
    write_offset_world(tmp_path / "w", 3, 4, (1.0, 1.0, 1.0), **small)
    assert not np.array_equal(rights(shifted)[1][0], imgs[0])  # another offset: rendered again
    (shifted / "rig_offset.json").unlink()  # as a kill before the record leaves it
    write_offset_world(tmp_path / "w", 3, 4, (1.0, 1.0), **small)
    assert all(np.array_equal(a, b) for a, b in zip(rights(shifted)[1], imgs, strict=True))


def test_revisit_yaw_turns_the_cameras_after_the_first_lap_only():
    """revisit_yaw_deg (detector studies of revisits seen at an angle): frames of the first
    lap are unchanged, later ones turned by exactly that angle about the vertical, in the
    poses, the rendered view and the co-visibility; the default changes nothing."""
    from slam.datasets.synthetic.covisibility import Covisibility
    from slam.datasets.synthetic.trajectory import PHASE_CIRCUIT

    opts = {**SMALL, "width": 160, "height": 48, "lidar": False}
    plain = make_sequence(seed=3, **opts)
    turned = make_sequence(seed=3, revisit_yaw_deg=30.0, **opts)
    lap = plain.drive.phase == PHASE_CIRCUIT
    assert lap.any() and (~lap).any()
    # world = first camera, which is on the first lap: first-lap poses agree exactly
    assert np.array_equal(plain.gt_poses[lap], turned.gt_poses[lap])
    for k in np.nonzero(~lap)[0][:5]:
        R = plain.gt_poses[k, :3, :3].T @ turned.gt_poses[k, :3, :3]
        assert np.allclose(plain.gt_poses[k, :3, 3], turned.gt_poses[k, :3, 3])
        # camera y points down: a left turn of 30 deg is -30 deg about the camera's y axis
        assert np.allclose(R, cv2.Rodrigues(np.array([0.0, -np.radians(30.0), 0.0]))[0],
                           atol=1e-9)
        assert turned.camera_yaw(k) == pytest.approx(float(plain.drive.yaw[k]) + np.radians(30))
    k = int(np.nonzero(~lap)[0][0])
    assert not np.array_equal(plain[k].left, turned[k].left)
    assert np.array_equal(plain[0].left, turned[0].left)
    fwd = Covisibility(turned)._frame(k)[2]  # the co-visibility looks the turned way
    assert np.allclose(fwd, [np.cos(turned.camera_yaw(k)), np.sin(turned.camera_yaw(k))])
    assert np.array_equal(make_sequence(seed=3, revisit_yaw_deg=0.0, **opts).gt_poses,
                          plain.gt_poses)
    with pytest.raises(ValueError, match="lidar off"):
        make_sequence(seed=3, revisit_yaw_deg=30.0, **{**opts, "lidar": True})


def test_revisit_shift_drives_the_revisit_in_another_lane():
    """revisit_shift_m (the back end's select towns): the first lap and the U-turn are
    unchanged; in the middle of the same-direction revisit the vehicle (cameras and LiDAR)
    runs exactly shift_m to the left of the plain drive, heading along it; the lane change is
    smooth (no step faster than the drive's own), and its loops are a lane apart."""
    from slam.datasets.synthetic.trajectory import PHASE_CIRCUIT, PHASE_SAME

    plain, shifted = make_sequence(seed=3), make_sequence(seed=3, revisit_shift_m=3.5)
    same = np.nonzero(plain.phases == PHASE_SAME)[0]
    assert same.size > 80 and np.array_equal(plain.phases, shifted.phases)
    other = plain.phases != PHASE_SAME
    assert np.array_equal(plain.gt_poses[other], shifted.gt_poses[other])
    held = same[41:-41]  # after the lane change, before the change back
    assert held.size > 10
    for k in held:
        left = np.array([-np.sin(plain.drive.yaw[k]), np.cos(plain.drive.yaw[k])])
        np.testing.assert_allclose(shifted.drive.xy[k], plain.drive.xy[k] + 3.5 * left,
                                   atol=1e-9)
        assert shifted.drive.yaw[k] == pytest.approx(plain.drive.yaw[k], abs=1e-9)
        xy, yaw = shifted.lidar_origin_map(k)  # the LiDAR moves with the vehicle
        assert yaw == shifted.drive.yaw[k]
        assert np.linalg.norm(xy - shifted.drive.xy[k]) == pytest.approx(0.27)
    steps = np.linalg.norm(np.diff(shifted.gt_poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 1.1 * np.linalg.norm(np.diff(plain.gt_poses[:, :3, 3], axis=0),
                                              axis=1).max()
    lap = np.nonzero(plain.phases == PHASE_CIRCUIT)[0]
    gaps = [np.linalg.norm(shifted.gt_poses[lap, :3, 3] - shifted.gt_poses[k, :3, 3],
                           axis=1).min() for k in held]
    assert 3.3 < min(gaps) and max(gaps) < 3.7  # the nearest first-lap frame: a lane away
    assert shifted.loop_matrix[held].any(axis=1).all()  # still loops under the 6 m rule
    assert np.array_equal(make_sequence(seed=3, revisit_shift_m=0.0).gt_poses, plain.gt_poses)
