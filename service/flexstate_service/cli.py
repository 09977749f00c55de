"""The ``flexstate`` command line: one dispatcher, one module per subcommand.

Each subcommand lives in its own module exposing ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Modules keep heavy imports
(OpenCV, scikit-learn, zenoh) inside ``run`` so ``flexstate --help`` stays fast
and the client commands never pull in the learning stack.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from flexstate.errors import ConfigError, FlexstateError

__all__ = ["COMMANDS", "build_parser", "main"]

# name -> module implementing it. Order is the order shown in --help.
COMMANDS: dict[str, str] = {
    "demo": "flexstate_clients.demo",
    "train": "flexstate_service.commands.train",
    "classify": "flexstate_service.commands.classify",
    "evaluate": "flexstate_service.commands.evaluate",
    "info": "flexstate_service.commands.info",
    "simulate": "flexstate_service.commands.simulate",
    "serve": "flexstate_service.serve",
    "router": "flexstate_service.router",
    "keys": "flexstate_service.keys",
    "sub": "flexstate_clients.sub",
    "query": "flexstate_clients.query",
    "replay": "flexstate_clients.replay",
    "record": "flexstate_clients.record",
    "view": "flexstate_clients.view",
}


def _load(name: str):
    try:
        return importlib.import_module(COMMANDS[name])
    except ModuleNotFoundError as exc:
        if exc.name and COMMANDS[name].startswith(exc.name):
            return None  # command not built yet in this checkout
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexstate",
        description="Learn temporal state models of flexible objects from video and "
        "tell, while a manipulation happens, what state it is in and whether it will succeed.",
    )
    parser.add_argument("--version", action="version", version=f"flexstate {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = _load(name)
        if module is None:
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("flexstate")
    except PackageNotFoundError:
        return "unknown"


BACKEND_ENV = "FLEXSTATE_BACKEND"


def set_backend_from_env() -> None:
    """``FLEXSTATE_BACKEND=auto|numba|numpy`` chooses the hot paths' implementation for the
    whole command (the learning core reads no environment; it takes ``accel.set_backend``)."""
    choice = os.environ.get(BACKEND_ENV, "").strip().lower()
    if not choice:
        return
    from flexstate import accel

    if choice not in accel.BACKENDS:
        raise ConfigError(f"{BACKEND_ENV}={choice!r}: choose one of {', '.join(accel.BACKENDS)}")
    try:
        accel.set_backend(choice)
    except ImportError as exc:
        raise ConfigError(f"{BACKEND_ENV}={choice!r}: numba cannot be imported ({exc}); "
                          "install the 'fast' extra or choose numpy") from None


def quiet_opencv() -> None:
    """OpenCV's own WARN lines (a camera index that does not open) and FFmpeg's decoder
    chatter (a damaged frame) reach stderr beside flexstate's line that names the same
    problem; flexstate says it once. Set before OpenCV first logs (environment: the user's
    own settings win)."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")     # AV_LOG_QUIET
    if "cv2" in sys.modules:       # imported already (in-process use): its level too
        try:
            sys.modules["cv2"].utils.logging.setLogLevel(sys.modules["cv2"].utils.logging.LOG_LEVEL_ERROR)
        except AttributeError:
            pass


def main(argv: Sequence[str] | None = None) -> int:
    quiet_opencv()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        set_backend_from_env()
        return int(args._run(args) or 0)
    except FlexstateError as exc:
        # Expected failures (bad dataset, damaged model file, bad config): one clear line.
        print(f"flexstate {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Ctrl-C: said, not a silent exit (a command that has more to say says it itself).
        print(f"flexstate {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`flexstate info MODEL | head`): not an error of ours. Point
        # stdout at /dev/null so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141    # 128 + SIGPIPE, what a shell reports for a writer cut off by its pipe


if __name__ == "__main__":
    sys.exit(main())
