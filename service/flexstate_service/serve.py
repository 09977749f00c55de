"""``flexstate serve``: the streaming daemon (frames in, beliefs and decisions out over Zenoh).

Also runnable as ``python -m flexstate_service.serve [flags]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from flexstate_clients.zenoh_args import add_zenoh_arguments

if TYPE_CHECKING:
    import zenoh

    from flexstate_service.config import ServiceConfig

__all__ = ["HELP", "add_arguments", "zenoh_session_config", "run", "main"]

HELP = "run the streaming daemon: frames in, beliefs and early decisions out over Zenoh"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Every default is None so the TOML file (--config) shows through where a flag is absent;
    # the defaults the help names are ServiceConfig's own (written once, in config.py).
    from flexstate_service.config import ServiceConfig

    d = ServiceConfig()
    a = parser.add_argument
    a("--model", default=None, metavar="FILE",
      help="model file (default: the shipped 'dynamic' model)")
    a("--source", default=None, metavar="SRC",
      help="zenoh (frames on <prefix>/<cam>/frames; default), camera:INDEX_OR_URL or file:PATH")
    a("--cam", default=None, metavar="ID[,ID...]",
      help=f"camera id, one key chunk (default {d.cam}); several separated by commas (cam0,cam1) are "
           "served by this one process, each on its own keys (Zenoh frames only)")
    a("--prefix", default=None, help=f"key prefix (default {d.prefix})")
    a("--stride", type=int, default=None, metavar="N",
      help="process every N-th frame of an episode (default: the model's training stride)")
    a("--config", default=None, metavar="FILE.toml", help="TOML configuration; flags override it")
    a("--batch", type=int, default=None, metavar="B", help=f"most frames per feature batch (default {d.batch})")
    a("--ring", dest="ring_capacity", type=int, default=None, metavar="SLOTS",
      help=f"frame ring capacity (default {d.ring_capacity})")
    a("--busy-poll", action="store_const", const=True, default=None,
      help="wait for the next frame by polling without sleeping: keeps a core busy (and its "
           "caches warm) for a shorter capture->belief time; for a core of its own")
    a("--thread-per-camera", action="store_const", const=True, default=None,
      help="several cameras: a pipeline thread each instead of one thread serving them all (slower: "
           "kept to measure against, docs/multicam.md)")
    a("--frame-shape", default=None, metavar="HxW",
      help="frame size the daemon accepts (default: the model's training frames, else 256x256)")
    a("--pace", default=None, help="file source: native (default), max, or a multiple such as 2")
    a("--fps", type=float, default=None, help="file source: rate of a frame folder")
    a("--loop", type=int, default=None, help=f"file source: passes over the file, 0 = forever (default {d.loop})")
    a("--exit-when-done", action="store_const", const=True, default=None,
      help="file source: exit after the last pass is scored")
    a("--episodes", default=None, choices=["auto", "control", "source", "motion"],
      help="what delimits an episode: control messages, each file pass / the camera stream, "
           "or motion (default auto: control for zenoh, source otherwise)")
    a("--max-episode-frames", type=int, default=None, metavar="N",
      help=f"end an episode after N source frames (default {d.max_episode_frames} = never)")
    a("--decision-history", type=int, default=None, metavar="N",
      help=f"recent decisions kept for late subscribers (default {d.decision_history})")
    a("--preview-hz", type=float, default=None, metavar="HZ",
      help=f"preview images a second on <prefix>/<cam>/preview for `flexstate view` (default {d.preview_hz:g}; 0 = off)")
    a("--status-interval-ms", type=float, default=None, metavar="MS",
      help=f"a status answer is rebuilt at most every MS ms, a snapshot between (default {d.status_interval_ms:g})")
    a("--status-max-hz", type=float, default=None, metavar="HZ",
      help=f"most status answers a second per camera; queries beyond go unanswered (default {d.status_max_hz:g})")
    a("--seed", type=int, default=None, help="key-point sampling seed (default: the model's)")
    a("--learn", action="store_const", const=True, default=None,
      help="on-line learning: fold the outcomes told on <prefix>/<cam>/outcome into the live model")
    a("--learn-to", default=None, metavar="FILE",
      help="learn, and write the model to FILE in batches, atomically; served refits are also kept as "
           "FILE.versions/vNNNN.flexmodel, and FILE's old content as a version before it is first replaced "
           "(serve FILE, or a version, to go on)")
    a("--refit-every", type=int, default=None, metavar="N",
      help=f"refit the whole model in the background after every N learnt episodes (default {d.refit_every}; 0 = never)")
    a("--learn-actions", default=None, metavar="A,B,...",
      help="the labels an outcome may carry (default: the model's actions; a new one named here starts a new action)")
    a("--learn-keep", type=int, default=None, metavar="N",
      help=f"told episodes kept per action to learn from, the newest (default {d.learn_keep}; trained ones always kept)")
    a("--learn-hold", type=int, default=None, metavar="N",
      help=f"ended episodes held for an outcome still to come (default {d.learn_hold}, at most learn_keep_mb MB)")
    a("--log-level", default=None, choices=["debug", "info", "warning", "error"])
    a("--log-format", default=None, choices=["kv", "json"], help=f"log lines on stderr (default {d.log_format})")
    add_zenoh_arguments(parser)


def _flag_values(args: argparse.Namespace) -> dict[str, object]:
    """The parsed flags that set a ServiceConfig field (a flag's dest is the field's name);
    the Zenoh fields, which the file sets in its [zenoh] table, come in ``_with_zenoh_flags``."""
    import dataclasses

    from flexstate_service.config import ServiceConfig

    return {f.name: getattr(args, f.name) for f in dataclasses.fields(ServiceConfig)
            if hasattr(args, f.name) and not f.name.startswith("zenoh_")}


def zenoh_session_config(cfg: ServiceConfig, args: argparse.Namespace | None = None) -> zenoh.Config:
    """The daemon's ``zenoh.Config``: the standard Zenoh flags in ``args`` (``--mode``,
    ``--connect``, ``--listen``, ``--zenoh-config``, ``--cfg``) over the TOML file's
    ``[zenoh]`` table in ``cfg``; with neither, it listens on the default loopback endpoint.
    Built here, at the edge, and handed to ``Daemon.run`` (zenoh-python's
    ``examples/common/common.py``)."""
    import zenoh

    from flexstate.errors import ConfigError
    from flexstate_clients.zenoh_args import zenoh_config, zenoh_reason

    try:
        return zenoh_config(args, role="server", mode=cfg.zenoh_mode,
                            connect=list(cfg.zenoh_connect) if cfg.zenoh_connect else None,
                            listen=list(cfg.zenoh_listen) if cfg.zenoh_listen else None,
                            zenoh_config=cfg.zenoh_config)
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError(f"Zenoh configuration: {zenoh_reason(exc)}") from None


def _with_zenoh_flags(cfg: ServiceConfig, args: argparse.Namespace) -> ServiceConfig:
    """The standard Zenoh flags override the file's [zenoh] table (status.config shows them)."""
    return cfg.replace(
        zenoh_mode=getattr(args, "mode", None) or cfg.zenoh_mode,
        zenoh_connect=getattr(args, "connect", None) or cfg.zenoh_connect,
        zenoh_listen=getattr(args, "listen", None) or cfg.zenoh_listen,
        zenoh_config=getattr(args, "zenoh_config", None) or cfg.zenoh_config)


def _named(args: argparse.Namespace, field: str, value: object) -> str:
    """How the user set ``field``: its flag where one was given, else the config file's key."""
    flag = f"--{field.replace('_', '-')}"
    if getattr(args, field, None) is None and getattr(args, "config", None):
        return f"{args.config}: {field} = {value!r}"
    return f"{flag} {value}"


def _drop(args: argparse.Namespace, field: str) -> str:
    """What to do to unset ``field``: drop its flag, or its key from the config file."""
    if getattr(args, field, None) is None and getattr(args, "config", None):
        return f"remove {field} from {args.config}"
    return f"drop --{field.replace('_', '-')}"


def _config_as_typed(args: argparse.Namespace, load_config) -> ServiceConfig:
    """The config from the file and the flags; a value it refuses is named where the user set
    it: its flag (``--stride 0``, ``--ring 0``) or the file's key (``serve.toml: stride = 0``),
    not the field behind it (``stride=0``, ``ring_capacity=0``)."""
    from flexstate.errors import ConfigError

    flags = _flag_values(args)
    try:
        return load_config(args.config, **flags)
    except ConfigError as exc:
        field, sep, rest = str(exc).partition("=")
        value, _, why = rest.partition(": ")
        if not sep or not why or field not in flags:
            raise
        if flags[field] is not None:      # a flag: its spelling (--ring sets ring_capacity)
            opt = {"ring_capacity": "--ring"}.get(field, f"--{field.replace('_', '-')}")
            raise ConfigError(f"{opt} {value}: {why}") from None
        if args.config:
            raise ConfigError(f"{args.config}: {field} = {value}: {why}") from None
        raise


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from flexstate.errors import FlexstateError, ModelFileError
    from flexstate.io.persist import load_model
    from flexstate_service.config import load_config
    from flexstate_service.daemon import Daemon, install_signal_handlers
    from flexstate_service.logs import setup_logging

    cfg = _with_zenoh_flags(_config_as_typed(args, load_config), args)
    setup_logging(cfg.log_level, cfg.log_format)
    spec = cfg.source_spec
    if spec.kind == "file" and not Path(str(spec.target)).exists():
        raise FlexstateError(f"--source file:{spec.target}: no such video file or frame folder")
    if cfg.model is None:
        from flexstate.io.zoo import default_model_path

        try:
            model_path = default_model_path("dynamic")
        except FlexstateError as exc:
            raise FlexstateError(f"no --model given and no shipped default model: {exc}") from None
    else:
        model_path = Path(cfg.model)
        if not model_path.is_file():
            raise ModelFileError(f"--model {model_path}: no such file (train one with `flexstate train`)")
    model = load_model(model_path)
    if cfg.frame_shape is not None and model.frame_shape is not None and cfg.frame_shape != model.frame_shape:
        from flexstate.errors import ConfigError

        h, w = cfg.frame_shape
        mh, mw = model.frame_shape
        # The one frame-size rule (flexstate.io.data.frame_size_problem): never resized, so
        # every frame of this size would be rejected; say it now, not in the counters.
        raise ConfigError(f"{_named(args, 'frame_shape', f'{h}x{w}')}: the model {model_path} was trained on "
                          f"{mh}x{mw} (HxW) frames and frames are not resized; {_drop(args, 'frame_shape')} (the model's "
                          f"size is the default) or train a model on {h}x{w} frames")
    if cfg.learn and cfg.stride is not None and cfg.stride != model.stride:
        from flexstate.errors import ConfigError

        raise ConfigError(f"{_named(args, 'stride', cfg.stride)} with learning on: learning records the episodes "
                          f"at the model's stride ({model.stride}); {_drop(args, 'stride')} or retrain at that stride")
    if model.method == "events" and cfg.stride not in (None, 1):
        from flexstate.errors import ConfigError

        raise ConfigError(f"{_named(args, 'stride', cfg.stride)}: the model {model_path} (method events) reads "
                          f"every frame (its still runs are counted in frames); {_drop(args, 'stride')}")
    if cfg.learn_to is not None:
        out = Path(cfg.learn_to).resolve()
        if not out.parent.is_dir():
            from flexstate.errors import ConfigError

            raise ConfigError(f"{_named(args, 'learn_to', cfg.learn_to)}: folder {out.parent} does not exist")
    conf = zenoh_session_config(cfg, args)
    from flexstate_service.security import CertificateWatch, check_role_config

    check_role_config(conf, cfg.zenoh_config, "serve", "daemon")    # not the router's, nor a viewer's
    # An expired certificate: said here in one line (Zenoh says only "Unable to connect").
    certs = CertificateWatch.of(conf)
    certs.check()
    daemon = Daemon(cfg, model, model_path)
    daemon.cert_watch = certs
    certs.start(daemon.stop)       # daily, and the moment one expires: a line, and status says it
    install_signal_handlers(daemon.stop)
    return daemon.run(conf)


def main(argv: Sequence[str] | None = None) -> int:
    from flexstate_service.cli import main as cli_main

    return cli_main(["serve", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
