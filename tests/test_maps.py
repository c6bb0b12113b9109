"""Maps you can come back to: a saved state continued by another input (`--map`) and
every frame of an input localised against a saved map (`rvggt localize`,
`rvggt_jax.localize`), which leaves the map as it was."""

import json
import shutil

import jax
import numpy as np
import pytest

import rvggt_jax
from rvggt_jax.cli import main
from rvggt_jax.retrieval import RetrievalConfig
from rvggt_jax.stream import PREDICTIONS

OUTPUTS = (*PREDICTIONS, "selected", "selected_scores")


@pytest.fixture(scope="module")
def walks(images, tmp_path_factory):
    """Two walks through one place (the first 3 and the next 3 frames of `images`) and
    both as one input."""
    root = tmp_path_factory.mktemp("walks")
    files = sorted(images.iterdir())
    for name, part in (("a", files[:3]), ("b", files[3:6]), ("ab", files[:6])):
        (root / name).mkdir()
        for f in part:
            shutil.copy(f, root / name / f.name)
    return root


def _run(*args):
    code = main([str(a) for a in args])
    assert code == 0
    return code


def _state_leaves(path):
    data = np.load(path)
    return {k: data[k] for k in data.files if k != "__meta__"}, json.loads(str(data["__meta__"]))


@pytest.mark.slow
def test_a_map_continued_by_another_input_equals_one_run_over_both(walks, weights, tmp_path):
    """A then `B --map A` gives B's frames exactly the outputs, numbers and selections one
    run over A and B gave them, and saves the state that run saved (bit for bit); a
    resume of the continued run knows where B's frames start."""
    w = walks
    _run("reconstruct", w / "a", *weights, "--out", tmp_path / "a", "--save-state", tmp_path / "a.npz")
    _run("reconstruct", w / "b", *weights, "--out", tmp_path / "b", "--map", tmp_path / "a.npz",
         "--save-state", tmp_path / "b.npz")  # fmt: skip
    _run("reconstruct", w / "ab", *weights, "--out", tmp_path / "ab", "--save-state", tmp_path / "ab.npz")
    continued = json.loads((tmp_path / "b" / "cameras.json").read_text())["frames"]
    whole = json.loads((tmp_path / "ab" / "cameras.json").read_text())["frames"]
    assert [f["frame"] for f in continued] == [3, 4, 5]
    for mine, theirs in zip(continued, whole[3:], strict=True):
        assert mine == theirs
    retrieval = json.loads((tmp_path / "b" / "retrieval.json").read_text())["frames"]
    assert retrieval == json.loads((tmp_path / "ab" / "retrieval.json").read_text())["frames"][3:]
    assert any(f < 3 for row in retrieval for f in row["selected"][1:])  # B retrieves A's frames beyond the anchor
    assert (tmp_path / "b" / "depth" / "000003.png").is_file()  # numbered on
    record = json.loads((tmp_path / "b" / "run.json").read_text())
    assert record["map"] == {"continued": str(tmp_path / "a.npz"), "map_frames": 3}
    (mine, meta), (theirs, _) = _state_leaves(tmp_path / "b.npz"), _state_leaves(tmp_path / "ab.npz")
    assert mine.keys() == theirs.keys() and meta["frames"] == 6 and meta["first_number"] == 3
    for name in mine:
        np.testing.assert_array_equal(mine[name], theirs[name], err_msg=name)


def test_a_continued_maps_run_resumes_after_its_own_frames(walks, weights, tmp_path, capsys):
    """Resuming `B --map A` from its saved state skips B's frames in it (not the map's
    too); resuming B from A's state is refused as another input."""
    _run("reconstruct", walks / "a", *weights, "--out", tmp_path / "a", "--save-state", tmp_path / "a.npz")
    _run("reconstruct", walks / "b", *weights, "--max-frames", 2, "--out", tmp_path / "b", "--map",
         tmp_path / "a.npz", "--save-state", tmp_path / "b.npz")  # fmt: skip
    _run("reconstruct", walks / "b", *weights, "--out", tmp_path / "b2", "--resume", tmp_path / "b.npz")
    _run("reconstruct", walks / "ab", *weights, "--out", tmp_path / "ab")
    resumed = json.loads((tmp_path / "b2" / "cameras.json").read_text())["frames"]
    whole = json.loads((tmp_path / "ab" / "cameras.json").read_text())["frames"]
    assert [f["frame"] for f in resumed] == [5] and resumed[0] == whole[5]
    capsys.readouterr()
    assert main(["reconstruct", str(walks / "b"), *weights, "--out", str(tmp_path / "r"), "--resume",
                 str(tmp_path / "a.npz")]) == 2  # fmt: skip
    assert "another input" in capsys.readouterr().err


def test_map_flags_are_checked_in_one_line(walks, weights, tmp_path, capsys):
    _run("reconstruct", walks / "a", *weights, "--out", tmp_path / "a", "--save-state", tmp_path / "a.npz")
    capsys.readouterr()
    cases = [
        (["--map", tmp_path / "a.npz", "--resume", tmp_path / "a.npz"], "not both"),
        (["--map", tmp_path / "missing.npz"], "does not exist"),
        (["--map", tmp_path / "a.npz", "--top-k", "3"], "another options"),
        (["--map", tmp_path / "a.npz", "--capacity", "7"], "cannot change it"),
        (["--map", tmp_path / "a.npz", "--size", "84"], "saved state's are 70x56"),
    ]
    for i, (extra, message) in enumerate(cases):
        code = main(["reconstruct", str(walks / "b"), *weights, *map(str, extra), "--out", str(tmp_path / f"o{i}")])
        err = capsys.readouterr().err
        assert code == 2 and message in err and err.count("\n") == 1, (extra, err)
    # A map belongs to the weights that made it: continued or localised with others, refused.
    at = weights.index("--weights") + 1
    other = tmp_path / "other.safetensors"
    data = bytearray(open(weights[at], "rb").read())
    data[-3] ^= 0x40  # one float of the last tensor: same config, other weights
    other.write_bytes(bytes(data))
    others = [*weights[:at], str(other), *weights[at + 1 :]]
    for i, command in enumerate(
        [["reconstruct", str(walks / "b"), *others, "--map"], ["localize", *others[: others.index("--size") + 2]]]
    ):
        args = [*command, str(tmp_path / "a.npz")] if command[0] == "reconstruct" else [
            command[0], str(tmp_path / "a.npz"), str(walks / "b"), *command[1:]]  # fmt: skip
        code = main([*args, "--out", str(tmp_path / f"w{i}")])
        err = capsys.readouterr().err
        assert code == 2 and "other weights" in err and err.count("\n") == 1, (command[0], err)


@pytest.mark.xla_defaults
@pytest.mark.slow
def test_localize_reads_the_map_and_never_changes_it(walks, weights, tmp_path, reference_dir):
    """`rvggt localize A B`: B's first frame gets exactly what the continuation `B --map A`
    gave it (both see all of A and nothing else), every frame names the map frames it
    retrieved, and the map file is byte for byte what it was."""
    _run("reconstruct", walks / "a", *weights, "--out", tmp_path / "a", "--save-state", tmp_path / "a.npz")
    before = (tmp_path / "a.npz").read_bytes()
    model = weights[: weights.index("--size") + 2]  # weights, config and size: the rest comes from the map
    _run("localize", tmp_path / "a.npz", walks / "b", *model, "--out", tmp_path / "loc")
    _run("reconstruct", walks / "b", *weights, "--out", tmp_path / "b", "--map", tmp_path / "a.npz")
    assert (tmp_path / "a.npz").read_bytes() == before
    located = json.loads((tmp_path / "loc" / "cameras.json").read_text())["frames"]
    continued = json.loads((tmp_path / "b" / "cameras.json").read_text())["frames"]
    assert [f["frame"] for f in located] == [0, 1, 2]
    assert {k: v for k, v in located[0].items() if k != "frame"} == {
        k: v for k, v in continued[0].items() if k != "frame"
    }
    retrieval = json.loads((tmp_path / "loc" / "retrieval.json").read_text())["frames"]
    assert all(0 <= f < 3 for row in retrieval for f in row["selected"])  # map frames only
    record = json.loads((tmp_path / "loc" / "run.json").read_text())
    assert record["map"] == {"localized_against": str(tmp_path / "a.npz"), "map_frames": 3, "changed": False}
    assert record["state_saved_to"] is None and record["status"] == "done"
    # No revisits against a map: its frame numbers and the input's are not one sequence.
    assert record["loops"] is None and not (tmp_path / "loc" / "loops.json").exists()


@pytest.mark.xla_defaults
@pytest.mark.slow
def test_a_map_frame_localised_as_of_its_number_gets_its_streamed_outputs(reference_dir, tiny_cfg, tiny_params):
    """The rule: frame t localised with `as_of_frames[t] = t` sees the map as frame t saw
    it (the slots of frames t and later empty, t frames counted): every output, selection
    and score of the map's own run, bit for bit. The map is not consumed: localising
    twice gives the same bits. (The view changes the slot table only, so it is the same for
    every backend; the CPU's default one runs.)"""
    ref = np.load(reference_dir / "tiny_stream_retrieve.npz")
    frames = ref["frames"][:10].transpose(0, 2, 3, 1)
    options = rvggt_jax.StreamOptions(retrieval=RetrievalConfig(top_k=2, anchor=1), attention="cpu-flash")
    state, streamed = rvggt_jax.stream(tiny_params, frames, cfg=tiny_cfg, options=options, capacity=10)
    kept = [np.asarray(a).copy() for a in jax.tree.leaves(state)]
    replay = rvggt_jax.localize(tiny_params, state, frames, cfg=tiny_cfg, options=options, as_of_frames=np.arange(10))
    for name in OUTPUTS:
        np.testing.assert_array_equal(np.asarray(replay[name]), np.asarray(streamed[name]), err_msg=name)
    against_all = rvggt_jax.localize(tiny_params, state, frames, cfg=tiny_cfg, options=options)  # the same program
    again = rvggt_jax.localize(tiny_params, state, frames, cfg=tiny_cfg, options=options)
    for name in OUTPUTS:
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(against_all[name]), err_msg=name)
    assert (np.asarray(against_all.selected) >= 5).any()  # the whole map: later frames retrieved too
    for a, b in zip(jax.tree.leaves(state), kept, strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
