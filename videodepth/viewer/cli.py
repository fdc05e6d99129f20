"""wp-view: look at a run's result in the browser (camera path, points, depth, masks).

    wp-view OUT_DIR [--port P] [--host H] [--gt TRAJ.tum]

OUT_DIR is a wp-pose or wp-depth output folder. The page is served by viser; open the
printed URL (on a remote machine, forward the port: ssh -L P:localhost:P HOST). Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import sys

from wildpose import __version__
from wildpose.cli.common import HelpFormatter, non_negative_int, positive_int, run_command
from wildpose.errors import MissingPackageError, WildPoseError

__all__ = ["main", "build_parser", "viser_module", "start"]

DEFAULT_PORT = 8080


def build_parser() -> argparse.ArgumentParser:
    from .config import ViewerConfig

    ap = argparse.ArgumentParser(prog="wp-view", description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("out_dir", metavar="OUT_DIR", help="a wp-pose or wp-depth output folder")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--port", type=non_negative_int, default=DEFAULT_PORT, help="port to serve on (0: any free port)")
    ap.add_argument("--host", default="127.0.0.1",
                    help="address to listen on (0.0.0.0: every interface, reachable from other machines)")
    ap.add_argument("--gt", metavar="TRAJ.tum",
                    help="ground-truth trajectory (TUM: timestamp tx ty tz qx qy qz qw), drawn Sim(3)-aligned")
    ap.add_argument("--max-points", type=positive_int, default=ViewerConfig.max_points,
                    help="points sent to the browser at most (a random subset beyond)")
    return ap


def viser_module():
    """The ``viser`` module (optional dependency, extra ``view``)."""
    try:
        import viser
    except ImportError as e:
        raise MissingPackageError("wp-view needs viser: pip install 'wildpose[view]' (or pip install viser)") from e
    return viser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return run_command("wp-view", lambda: _run(args), errors=(WildPoseError, OSError, ImportError))


def start(args):
    """Load the folder and start serving it (in background threads); returns
    ``(server, data, handles)``: the ``viser.ViserServer``, the
    :class:`~videodepth.viewer.data.ViewData` and the GUI handles of :func:`~videodepth.viewer.server.build_scene`."""
    viser = viser_module()
    from .config import ViewerConfig
    from .data import load_view
    from .server import build_scene

    cfg = ViewerConfig(max_points=args.max_points)
    data = load_view(args.out_dir, args.gt, cfg)
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    handles = build_scene(server, data, cfg)
    _initial_camera(server, data, handles["radius"])
    return server, data, handles


def _run(args) -> int:
    server, data, _ = start(args)
    host = "localhost" if args.host in ("0.0.0.0", "127.0.0.1", "::") else args.host
    print(f"wp-view: {args.out_dir}: {len(data.c2w)} frames, {len(data.points)} points; "
          f"open http://{host}:{server.get_port()} (Ctrl-C stops)", flush=True)
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        print("\nwp-view: stopped", file=sys.stderr)
    finally:
        server.stop()
    return 0


def _initial_camera(server, data, radius: float) -> None:
    """Start behind and above the first camera, looking at the middle of the scene."""
    import numpy as np

    c2w = data.c2w[0]
    target = np.median(data.points, 0) if len(data.points) else data.c2w[:, :3, 3].mean(0)
    back, up = c2w[:3, 2], -c2w[:3, 1]
    server.initial_camera.position = tuple(c2w[:3, 3] - 0.8 * radius * back + 0.5 * radius * up)
    server.initial_camera.look_at = tuple(target)
    server.initial_camera.up = tuple(up)


if __name__ == "__main__":
    sys.exit(main())
