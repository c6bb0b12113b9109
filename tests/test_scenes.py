"""The procedural scene generator and the training datasets: deterministic by seed, depth
and poses that agree with each other (every frame's depth reprojects onto the others'),
and the evaluation loaders' layouts feeding the same trainer."""

import numpy as np
import pytest

from rvggt_jax.data import clips, scenes
from rvggt_jax.eval import datasets, synthetic

SIZE = (24, 32)


def _reprojection_agreement(depth_a, depth_b, c2w_a, c2w_b, k_a, k_b, min_overlap=0.1) -> float:
    """The share of frame a's pixels seen in frame b (in bounds, in front, not occluded by
    more than 5 %) whose depth in b agrees with b's own depth map to 5 % (nearest pixel: slanted floors
    change faster than that across one pixel at this size)."""
    h, w = depth_a.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(u - k_a[0, 2]) / k_a[0, 0] * depth_a, (v - k_a[1, 2]) / k_a[1, 1] * depth_a, depth_a], -1)
    world = cam @ c2w_a[:3, :3].T + c2w_a[:3, 3]
    b = (world - c2w_b[:3, 3]) @ c2w_b[:3, :3]  # into camera b
    z = b[..., 2]
    ub = k_b[0, 0] * b[..., 0] / z + k_b[0, 2]
    vb = k_b[1, 1] * b[..., 1] / z + k_b[1, 2]
    inside = (z > 0.05) & (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h) & (depth_a > 0)
    seen = depth_b[vb[inside].astype(int), ub[inside].astype(int)]
    visible = seen > 0.95 * z[inside]  # not hidden behind something nearer in b
    agree = np.abs(seen[visible] - z[inside][visible]) <= 0.05 * z[inside][visible]
    assert visible.sum() > min_overlap * depth_a.size, "the frames hardly overlap: the test would say nothing"
    return float(agree.mean())


def test_a_sequence_is_deterministic_by_seed_and_varies_with_it():
    a = scenes.sequence(3, 4, SIZE)
    b = scenes.sequence(3, 4, SIZE)
    c = scenes.sequence(4, 4, SIZE)
    for name in ("images", "depth", "c2w", "intrinsics"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not np.array_equal(a.images, c.images) and not np.array_equal(a.c2w, c.c2w)
    assert a.images.dtype == np.uint8 and a.images.shape == (4, *SIZE, 3)
    assert a.depth.shape == (4, *SIZE) and bool(np.all(a.depth > 0))
    rot = a.c2w[:, :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)


@pytest.mark.parametrize("path", scenes.PATHS)
def test_depth_reprojects_between_frames(path):
    """Frame 0's depth, carried into frame 1 by the true poses and intrinsics, lands on
    frame 1's depth: the ground truth is one consistent scene, not per-frame pictures."""
    seq = scenes.sequence(7, 48, (48, 64), path=path, laps=0.5)
    for j in (1, 2):
        share = _reprojection_agreement(
            seq.depth[0], seq.depth[j], seq.c2w[0], seq.c2w[j], seq.intrinsics[0], seq.intrinsics[j]
        )
        assert share > 0.85, (path, j, share)
    # A wrong pose breaks it: the check can fail.
    wrong = seq.c2w[1].copy()
    wrong[:3, 3] += 0.3
    k = seq.intrinsics
    assert _reprojection_agreement(seq.depth[0], seq.depth[1], seq.c2w[0], wrong, k[0], k[1], min_overlap=0.01) < 0.7


def test_loops_revisit_where_they_began():
    """A loop walked twice comes back: frame 0's camera centre is met again later on."""
    seq = scenes.sequence(5, 40, SIZE, path="loop", laps=2.0)
    centres = seq.c2w[:, :3, 3]
    spread = np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, -1)))
    later = np.linalg.norm(centres[15:] - centres[0], axis=-1)
    assert later.min() < 0.05 * spread


def test_scene_dataset_clips_are_deterministic_and_shaped():
    ds = clips.SceneDataset(seed=2, frames=5, size=SIZE, sequence_length=12, per_sequence=3)
    a, b = ds.clip(4), clips.SceneDataset(seed=2, frames=5, size=SIZE, sequence_length=12, per_sequence=3).clip(4)
    for name in ("images", "depth", "c2w", "intrinsics"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.images.shape == (5, *SIZE, 3) and a.depth.shape == (5, *SIZE) and a.c2w.shape == (5, 4, 4)
    assert not np.array_equal(ds.clip(0).images, ds.clip(4).images)


def test_consecutive_clips_come_from_different_rooms():
    """Clips in blocks of interleave * per_sequence: each block uses `interleave` rooms,
    each exactly per_sequence times, and every run of `interleave` consecutive clips
    visits each of them once (in room order, 24 clips in a row came from one room and
    training collapsed to the average room). A prefetched clip is the one asked for."""
    ds = clips.SceneDataset(seed=2, frames=3, size=SIZE, sequence_length=8, per_sequence=3, interleave=4)
    rooms = [ds.sequence_of(i) for i in range(24)]
    assert rooms[:12] == [0, 1, 2, 3] * 3 and rooms[12:] == [4, 5, 6, 7] * 3
    for start in range(0, 24, 4):
        assert len(set(rooms[start : start + 4])) == 4
    ds.prefetch(5)  # renders clip 5's room and the next block's on the worker
    fresh = clips.SceneDataset(seed=2, frames=3, size=SIZE, sequence_length=8, per_sequence=3, interleave=4)
    for i in (5, 17):
        np.testing.assert_array_equal(ds.clip(i).images, fresh.clip(i).images)
    a, b = ds.clip(0), ds.clip(1)
    assert not np.array_equal(a.depth[0], b.depth[0])  # two rooms


def test_an_idle_render_worker_ends_and_frees_its_dataset(monkeypatch):
    """The prefetch worker ends once nothing is queued for RENDER_IDLE_SECONDS, so a
    dataset no one holds is collected with its rendered rooms (a worker blocked on its
    queue forever kept every dataset a process made); the next prefetch starts another
    and its clips are the same."""
    import gc
    import weakref

    monkeypatch.setattr(clips, "RENDER_IDLE_SECONDS", 0.05)
    ds = clips.SceneDataset(seed=2, frames=3, size=SIZE, sequence_length=8, per_sequence=3, interleave=4)
    ds.prefetch(0)
    first = ds.clip(0).images
    worker = ds._worker
    worker.join(timeout=30)
    assert not worker.is_alive() and ds._worker is None
    ds.prefetch(1)  # a new worker
    assert ds._worker is not None and ds._worker is not worker
    np.testing.assert_array_equal(ds.clip(0).images, first)
    ds._worker.join(timeout=30)
    held = weakref.ref(ds)
    del ds
    gc.collect()
    assert held() is None


def test_clips_share_view_with_their_first_frame():
    """No clip frame turns more than MAX_TURN (or --max-turn) from frame 0, even cut from a fast walk
    (3 laps in 48 frames, 22 degrees a frame); a walk where no run fits gives its least
    turning run of stride 1."""
    import types

    scene = scenes.make_scene(5)
    fast = scenes.camera_path(scene, 48, 5, "loop", 3.0)
    seq = types.SimpleNamespace(images=np.zeros((48, 2, 2, 3), np.uint8), depth=np.zeros((48, 2, 2)),
                                c2w=fast, intrinsics=np.zeros((48, 3, 3)))  # fmt: skip
    assert clips.turn_from_first(fast[:10]).max() > clips.MAX_TURN  # the walk itself turns further
    for i in range(20):
        clip = clips.cut_clip(seq, 4, np.random.default_rng(i), clips.ClipCut(max_stride=4, shuffled=0.5))
        assert clips.turn_from_first(clip.c2w).max() <= clips.MAX_TURN
    wide = [clips.cut_clip(seq, 4, np.random.default_rng(i), clips.ClipCut(4, 0.5, max_turn=150.0)) for i in range(20)]
    turns = [clips.turn_from_first(c.c2w).max() for c in wide]  # --max-turn 150: wider clips, still bounded
    assert max(turns) > clips.MAX_TURN and max(turns) <= 150.0
    rng = np.random.default_rng(1)
    spin = np.tile(np.eye(4), (48, 1, 1))
    for j in range(48):  # a random orientation a frame: (almost surely) no run fits
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        spin[j, :3, :3] = q * np.sign(np.diag(r)) * np.sign(np.linalg.det(q * np.sign(np.diag(r))))
    seq.c2w = spin
    assert all(clips.turn_from_first(spin[s : s + 4]).max() > clips.MAX_TURN for s in range(45))
    clip = clips.cut_clip(seq, 4, np.random.default_rng(0), clips.ClipCut(max_stride=4, shuffled=0.0))
    turns = [clips.turn_from_first(spin[s : s + 4]).max() for s in range(45)]
    np.testing.assert_allclose(clips.turn_from_first(clip.c2w).max(), min(turns))


def test_revisit_clips_take_a_later_lap_of_the_same_view():
    """A clip cut as retrieval feeds a frame, on a loop walked three times: frames in time
    order, all within max_turn of the first, spread over the walk (gaps a run of
    neighbours never has, a lap or more); where no first frame has enough such frames,
    None (the usual cut then)."""
    import types

    scene = scenes.make_scene(5)
    walk = scenes.camera_path(scene, 48, 5, "loop", 3.0)  # 16 frames a lap
    seq = types.SimpleNamespace(images=np.zeros((48, 2, 2, 3), np.uint8), depth=np.zeros((48, 2, 2)),
                                c2w=walk, intrinsics=np.zeros((48, 3, 3)))  # fmt: skip
    gaps = []
    for i in range(20):
        idx = clips.revisit_clip(walk, 6, np.random.default_rng(i), 45.0)
        assert idx is not None and len(idx) == 6 and (np.diff(idx) > 0).all()
        assert clips.turn_from_first(walk[idx]).max() <= 45.0
        gaps.append(idx[-1] - idx[0])
    assert max(gaps) >= 16  # a lap or more between a clip's first and last frame
    cut = clips.ClipCut(max_stride=2, max_turn=45.0, revisits=1.0)
    clip = clips.cut_clip(seq, 6, np.random.default_rng(3), cut)
    rng = np.random.default_rng(3)
    rng.uniform()  # the draw that chose a revisit clip
    np.testing.assert_array_equal(clip.c2w, walk[clips.revisit_clip(walk, 6, rng, 45.0)])
    assert clips.revisit_clip(walk, 40, np.random.default_rng(0), 10.0) is None  # nothing fits: the usual cut


def test_the_evaluation_layouts_feed_the_trainer(tmp_path):
    """A 7-Scenes folder, read by the evaluation loader, becomes training clips whose depth
    and poses agree by reprojection (the loaders' pixel convention converted)."""
    synthetic.write_7scenes(tmp_path, n=6)
    seqs = datasets.seven_scenes(tmp_path, kf_every=1, resolution=(64, 48))
    ds = clips.SequenceDataset(
        seqs, frames=4, seed=0, cut=clips.ClipCut(max_stride=1, shuffled=0.0), load=clips.eval_sequence
    )
    assert ds.size == (48, 64)
    clip = ds.clip(0)
    assert clip.images.dtype == np.uint8 and clip.images.shape == (4, 48, 64, 3)
    share = _reprojection_agreement(
        clip.depth[0], clip.depth[1], clip.c2w[0], clip.c2w[1], clip.intrinsics[0], clip.intrinsics[1]
    )
    assert share > 0.8, share


def test_walks_keep_clear_of_furniture():
    """No camera passes within CLEARANCE of a box or sphere (the unfiltered rooms do)."""
    grazed = 0
    for seed in range(12):
        scene = scenes.make_scene(seed)
        centres = scenes.camera_path(scene, 48, seed)[:, :3, 3]
        cleared = scenes.clear_of(scene, centres)
        grazed += len(cleared.boxes) + len(cleared.spheres) < len(scene.boxes) + len(scene.spheres)
        assert len(cleared.surfaces) == 6 + len(cleared.boxes) + len(cleared.spheres)
        for sp in cleared.spheres:
            assert np.linalg.norm(centres - sp[:3], axis=-1).min() - sp[3] >= scenes.CLEARANCE
    assert grazed > 0, "no room needed clearing: the test would check nothing"
    # Nothing is rendered nearer than the clearance allows (z >= CLEARANCE * cos of the
    # widest ray's angle, under 55 degrees at these fields of view).
    for seed in (0, 1, 2):
        assert scenes.sequence(seed, 48, SIZE).depth.min() > scenes.CLEARANCE * np.cos(np.deg2rad(55))
