"""`--rerun FILE.rrd`: a Rerun recording of the stream on a "frame" timeline; or
`--rerun rerun+http://HOST:PORT/proxy`: the same, streamed live to a running Rerun viewer
(or `rerun --serve-grpc`, or `rerun --save F.rrd`) at that address.

Per frame: the input image, the depth and its confidence, the camera (pose as a
transform of `world/camera`, pinhole intrinsics on `world/camera/image`) and the
frame's points (at most `points_per_frame`, a seeded subset). The recording is written
to a temporary name and renamed when the run ends, so an aborted run leaves no
half-written .rrd (optional extra: `pip install 'rvggt-jax[rerun]'`).
"""

import re
import sys
from pathlib import Path

import numpy as np

from rvggt_jax.app import UserError
from rvggt_jax.files import checked, commit, new_temporary

CLOSE_SECONDS = 10.0  # how long the end of a run waits for a viewer to take the rest of the recording
VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
# Recordings a viewer did not take in CLOSE_SECONDS. Dropping one blocks in the SDK until
# the peer reads (its gRPC client waits without end), whether the garbage collector drops
# it mid-way through a later run or the interpreter's exit does: they are kept for the
# process's life, and `rvggt` exits without the interpreter's teardown once a run left
# one (`cli.run`).
_UNDELIVERED: list = []


def undelivered() -> int:
    """How many recordings of this process a viewer did not take."""
    return len(_UNDELIVERED)


def is_viewer_address(spec) -> bool:
    """A Rerun viewer's address (`rerun+http://127.0.0.1:9876/proxy`), not a file name."""
    return isinstance(spec, str) and spec.startswith(VIEWER_SCHEMES)


def _check_listening(host: str, port: int, address: str) -> None:
    import socket

    try:
        socket.create_connection((host, port), timeout=5).close()
    except OSError as e:
        raise UserError(
            f"--rerun {address}: no Rerun viewer listens there ({e.strerror or e}); start one first"
        ) from None


class RerunLog:
    def __init__(self, target: Path | str, points_per_frame: int = 20_000):
        """target: the .rrd file to write, or a viewer's address (`is_viewer_address`)."""
        try:
            import rerun as rr
        except ImportError:
            raise UserError("--rerun needs the rerun SDK: pip install 'rvggt-jax[rerun]'") from None
        self.rr, self.points_per_frame, self._closed = rr, points_per_frame, False
        self.rec = rr.RecordingStream("rvggt")
        if is_viewer_address(target):
            self.path = self._partial = None
            found = re.fullmatch(r"rerun(?:\+https?)?://(\[[0-9a-fA-F:.]+\]|[^/\s:\[\]]+):([0-9]+)/proxy", target)
            if not found:
                raise UserError(f"--rerun {target}: a viewer's address is rerun+http://HOST:PORT/proxy")
            if not 0 < int(found.group(2)) < 65536:
                raise UserError(f"--rerun {target}: port {found.group(2)} is outside 1-65535")
            # before any compute: an absent viewer would otherwise be found at the run's end
            _check_listening(found.group(1).strip("[]"), int(found.group(2)), target)
            self.rec.connect_grpc(target)
        else:
            self.path = checked(Path(target))  # the output guard
            if not self.path.parent.is_dir():
                raise UserError(f"--rerun {target}: folder {self.path.parent} does not exist")
            self._partial = new_temporary(self.path)  # a fresh name: never an existing file or link
            self.rec.save(str(self._partial))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # OpenCV camera axes: x right, y down, z forward

    def frame(
        self,
        number: int,
        image: np.ndarray,
        depth: np.ndarray,
        conf: np.ndarray,
        c2w: np.ndarray,
        k: np.ndarray,
        points: np.ndarray,
        colors: np.ndarray,
    ) -> None:
        """One frame: image float [H, W, 3] in [0, 1], depth and conf [H, W], c2w [3, 4],
        K [3, 3], points [n, 3] with colours uint8 [n, 3]."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(number))
        h, w = depth.shape
        rec.log("world/camera", rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]))
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=k, width=w, height=h))
        rec.log("world/camera/image/rgb", rr.Image(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)))
        rec.log("world/camera/image/depth", rr.DepthImage(depth.astype(np.float32), meter=1.0))
        rec.log("world/camera/confidence", rr.Image(conf.astype(np.float32)))
        if len(points) > self.points_per_frame:
            keep = np.random.default_rng(number).choice(len(points), self.points_per_frame, replace=False)
            points, colors = points[keep], colors[keep]
        rec.log("world/points", rr.Points3D(points, colors=colors))

    def _close_stream(self, seconds: float | None = None) -> None:
        """Hands the rest to the viewer for at most `seconds`, in a thread of its own: a peer
        that takes the connection but never reads (not a Rerun viewer) must not hold the run
        or its signals (the SDK's flush blocks in native code)."""
        import threading

        seconds = CLOSE_SECONDS if seconds is None else seconds
        failed = []

        def finish():
            try:
                self.rec.flush(timeout_sec=seconds)
                self.rec.disconnect()
            except Exception as e:  # noqa: BLE001 - whatever the SDK raises for a lost viewer
                failed.append(e)

        worker = threading.Thread(target=finish, daemon=True)
        worker.start()
        worker.join(seconds + 2)
        if worker.is_alive() or failed:
            _UNDELIVERED.append(self.rec)
            why = f" ({failed[0]})" if failed else f" in {seconds:.0f} s"
            print(f"warning: --rerun: the viewer did not take the whole recording{why}", file=sys.stderr)

    def close(self, keep: bool = True) -> None:
        """Finishes the file under its name (keep) or removes the partial one; once (a
        second call does nothing). Whatever the SDK raises while it writes the rest (a full
        disk) is one UserError line, and no partial file is left."""
        if self._closed:
            return
        self._closed = True
        if self.path is None:  # streamed to a viewer: nothing on disk
            self._close_stream()
            return
        if not keep:  # a failed run: the recording goes; an error here must not hide the run's own
            try:
                self.rec.disconnect()
            except Exception:  # noqa: BLE001, S110 - the SDK's errors have no common type
                pass
            self._partial.unlink(missing_ok=True)
            return
        try:
            self.rec.flush()
            self.rec.disconnect()
            commit(self._partial, self.path)
        except Exception as e:  # noqa: BLE001 - the SDK's errors have no common type
            detail = (getattr(e, "strerror", None) or str(e) or type(e).__name__).splitlines()[0]
            raise UserError(f"--rerun {self.path}: the recording could not be written ({detail})") from None
        finally:
            self._partial.unlink(missing_ok=True)  # after a commit, nothing is there any more
