"""On-line learning in the daemon (``flexstate serve --learn``; user's guide: docs/learning.md).

The robot controller tells the outcome of an episode on ``<prefix>/<cam>/outcome``
(``{v, episode, label, t_ns?}``); the daemon keeps it, and serves a new version from the next
episode on when one is earned. Who does what:

- the pipeline thread records what learning needs of each episode (the episode reader's
  ``learning_data``: shapeme histograms or read-out numbers, never frames) and hands it over
  when the episode ends (``episode_opened`` / ``episode_closed``: a lock taken twice an
  episode, never per frame); it takes a new model, if one is waiting, when it opens the next
  episode (``take_model``), so an episode is scored by one model from start to end;
- Zenoh's callback thread validates an outcome and binds it to its episode
  (``offer_wire``): an ended episode's record goes into the learning queue, an open or
  not yet seen episode's outcome waits (bounded in number and age, expired here and by the
  learner, never blocked by a refit); it never learns itself;
- the learner's own thread checks what is queued (a label outside ``learn_actions``, which
  default to the model's own, is refused; the same content already kept is not learnt
  twice; an outcome the serving model contradicts with high confidence is ``suspect``),
  applies it (``model.learn``), caps the kept set (``keep_per_action`` newest on-line
  episodes per action, the offline ones always kept), writes the file in batches (every
  ``write_every`` outcomes or ``write_s`` seconds, and at stop), and after every
  ``--refit-every`` learnt episodes refits the whole model in a child process (spawned, at
  nice 19: a refit is seconds of numpy and Python, which in a thread would hold the GIL
  against the frame path). The child also runs the gate (``flexstate.learning.gate``): a
  refit not as good as the model serving on the trusted evidence is refused, kept aside
  (``<file>.versions/refused-N.flexmodel``) and never served.

Versions: every served refit is also kept as ``<file>.versions/vN.flexmodel`` (a hard link
to the written file, the last ``keep_versions``); a file about to be replaced that no version
holds (the model the daemon started from, when ``--learn-to`` names it) becomes a version
first: ``--learn-to`` never loses the model the daemon started from.

Every outcome that cannot be learnt is counted by reason and logged, and changes nothing:
``wire`` (undecodable, empty or over-long label or id), ``label_not_allowed`` (outside
``learn_actions``), ``duplicate`` (an episode already told: learnt once),
``duplicate_content`` (the same numbers already kept), ``unknown_episode`` (never seen,
after a grace for a start still on its way), ``no_longer_held`` (seen, expired),
``not_ended`` (its episode did not end within ``outcome_wait_s``), ``not_recorded`` (no
processed frame, or longer than the record holds), ``waiting_full`` (``max_waiting``
outcomes already wait for their episode), ``queue_full``, ``learn_failed``, ``shutdown``
(still waiting when the daemon stopped).
"""

from __future__ import annotations

import copy
import logging
import multiprocessing
import os
import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexstate.learning import GATE_TOLERANCE, episode_counts, episode_key, is_suspect
from flexstate.methods.method import LearningMethod
from flexstate_clients.wire import WireError, check_outcome
from flexstate_service.logs import RateLimitedLog, event

__all__ = ["Learner", "LearnCounters", "Versions", "REJECT_REASONS", "HOLD_REFIT_ENV"]

_rl = RateLimitedLog()
REJECT_REASONS = ("wire", "label_not_allowed", "duplicate", "duplicate_content", "unknown_episode",
                  "no_longer_held", "not_ended", "not_recorded", "waiting_full", "queue_full", "learn_failed",
                  "shutdown")
MAX_QUEUE = 1024          # outcomes bound to their episode, waiting for the learner thread
MAX_IDS = 65_536          # episode ids remembered as seen / learnt (for the reasons above)
MAX_SUSPECT_LISTED = 32   # the newest suspect outcomes listed in status
# A test hook: while the file this names exists, a refit's child process holds its result
# (a refit held as long as a test needs, without sleeping in the test).
HOLD_REFIT_ENV = "FLEXSTATE_TEST_HOLD_REFIT"


@dataclass
class LearnCounters:
    outcomes: int = 0             # outcome messages received
    learnt: int = 0               # episodes folded into the model (kept)
    rejected: dict[str, int] = field(default_factory=dict)
    expired: int = 0              # ended episodes dropped from the store untold (bounded)
    kept_dropped: int = 0         # on-line episodes dropped from the kept set (keep_per_action)
    suspect: int = 0              # learnt outcomes the serving model contradicted with confidence
    refits: int = 0               # refits served (passed the gate)
    refits_refused: int = 0       # refits the gate refused (kept aside, never served)
    refits_skipped: int = 0       # a refit that could not run (too few episodes per action)
    refit_failures: int = 0
    written: int = 0              # writes of --learn-to
    write_errors: int = 0


def _refit_child(conn: Any) -> None:
    """In a spawned child process: the path of a model file in; out, the refitted model's
    bytes without its training episodes (the parent has them), the gate's verdict and which
    kept episodes the refit was fitted on (msgpack); b"" for no refit, b"ERR..." on error.
    Only small things cross: a model with megabytes of episodes packed or unpacked in the
    daemon holds the GIL against the frame path for milliseconds."""
    try:
        os.nice(19)
    except OSError:
        pass
    import msgpack
    from threadpoolctl import threadpool_limits

    from flexstate.io.persist import load_model, model_bytes
    from flexstate.learning import gate

    threadpool_limits(1)
    path, tolerance = conn.recv_bytes().decode().split("\n")
    try:
        current = load_model(path)
        assert isinstance(current, LearningMethod)
        new = current.refit()
        out = b""
        if new is not None:
            verdict = gate(current, new, tolerance=float(tolerance))
            fitted = [bool(e.fitted) for e in new.training.episodes]
            new.training = None
            out = msgpack.packb({"model": model_bytes(new), "verdict": verdict.to_dict(), "fitted": fitted})
        hold = os.environ.get(HOLD_REFIT_ENV)
        while hold and os.path.exists(hold):
            time.sleep(0.02)
        conn.send_bytes(out)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which counts it
        conn.send_bytes(b"ERR" + f"{type(exc).__name__}: {exc}".encode()[:2000])
    conn.close()


class Versions:
    """The numbered versions kept beside a learnt file ``F``: ``F.versions/vN.flexmodel``
    (hard links, no copy: a version is the file as it was written), the last ``keep`` of
    them, and the refused refits, ``refused-N.flexmodel`` (the last ``keep_refused``). A
    version whose file is ``pinned`` (the model the daemon started from) is never removed."""

    _NAME = re.compile(r"^(v|refused-)(\d+)\.flexmodel$")

    def __init__(self, path: Path, keep: int = 5, keep_refused: int = 3, pinned: tuple[int, int] | None = None) -> None:
        self.path = path
        self.folder = path.with_name(path.name + ".versions")
        self.keep = keep
        self.keep_refused = keep_refused
        self.pinned = pinned

    @staticmethod
    def folder_of(path: Path) -> Path:
        return path.with_name(path.name + ".versions")

    def numbered(self, kind: str = "v") -> list[tuple[int, Path]]:
        if not self.folder.is_dir():
            return []
        out = []
        for p in self.folder.iterdir():
            m = self._NAME.match(p.name)
            if m and m.group(1) == kind:
                out.append((int(m.group(2)), p))
        return sorted(out)

    def next_number(self) -> int:
        nums = [n for n, _ in self.numbered("v")] + [n for n, _ in self.numbered("refused-")]
        return max(nums, default=0) + 1

    def _link(self, src: Path, dst: Path) -> None:
        self.folder.mkdir(exist_ok=True)
        try:
            os.link(src, dst)
        except OSError:      # a file system without hard links: a copy
            import shutil

            shutil.copy2(src, dst)

    def preserve(self) -> Path | None:
        """Before ``path`` is replaced: make it a version unless one already is that file."""
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        for _, p in self.numbered("v"):
            s = p.stat()
            if (s.st_dev, s.st_ino) == (st.st_dev, st.st_ino):
                return None
        dst = self.folder / f"v{self.next_number():04d}.flexmodel"
        self._link(self.path, dst)
        return dst

    def add(self, number: int) -> Path:
        """The file just written is version ``number``."""
        dst = self.folder / f"v{number:04d}.flexmodel"
        self._link(self.path, dst)
        self._prune("v", self.keep)
        return dst

    def refused(self, model: LearningMethod) -> Path:
        from flexstate.io.persist import save_model

        self.folder.mkdir(exist_ok=True)
        dst = save_model(model, self.folder / f"refused-{self.next_number():04d}.flexmodel")
        self._prune("refused-", self.keep_refused)
        return dst

    def _prune(self, kind: str, keep: int) -> None:
        items = self.numbered(kind)
        for _, p in items[:max(0, len(items) - keep)]:
            s = p.stat()
            if self.pinned is not None and (s.st_dev, s.st_ino) == self.pinned:
                continue
            p.unlink(missing_ok=True)


class Learner:
    """Parameters
    ----------
    model : the served model at the start; learn_to : file to write to, or None; model_path :
    the file ``model`` was loaded from (kept as a version, never lost, when ``learn_to`` is
    that file); refit_every : refit after this many learnt episodes (0: never);
    learn_actions : the labels accepted (None: the model's own actions); keep_per_action :
    on-line episodes kept per action (the newest; offline ones always); hold_episodes /
    hold_bytes : bound on the ended episodes held untold; outcome_wait_s : how long an
    outcome waits for its open episode's end; unknown_grace_s : how long an outcome for an
    unseen episode waits for its start; max_waiting : outcomes waiting for their episode at
    most; write_every / write_s : a write after this many learnt outcomes or this many
    seconds after the first unwritten one (and at stop, and at every refit);
    keep_versions : numbered versions kept beside ``learn_to``; gate_tolerance : see
    ``flexstate.learning.gate``.
    """

    def __init__(self, model: LearningMethod, *, learn_to: str | Path | None = None, model_path: str | Path | None = None,
                 refit_every: int = 10, learn_actions: tuple[str, ...] | None = None, keep_per_action: int = 256,
                 hold_episodes: int = 256, hold_bytes: int = 64 << 20, outcome_wait_s: float = 30.0,
                 unknown_grace_s: float = 1.0, max_waiting: int = 4096, write_every: int = 16,
                 write_s: float = 10.0, keep_versions: int = 5, gate_tolerance: float = GATE_TOLERANCE,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.model = model                  # the learner's current version (its thread only)
        self.learn_to = None if learn_to is None else Path(learn_to)
        self.refit_every = int(refit_every)
        self.learn_actions = frozenset(model.actions if learn_actions is None else learn_actions)
        self.keep_per_action = int(keep_per_action)
        self.hold_episodes = int(hold_episodes)
        self.hold_bytes = int(hold_bytes)
        self.outcome_wait_s = outcome_wait_s
        self.unknown_grace_s = unknown_grace_s
        self.max_waiting = int(max_waiting)
        self.write_every = int(write_every)
        self.write_s = float(write_s)
        self.gate_tolerance = float(gate_tolerance)
        self.clock = clock
        self.counters = LearnCounters()
        pinned = None
        if model_path is not None and Path(model_path).exists():
            st = Path(model_path).stat()
            pinned = (st.st_dev, st.st_ino)
        self.versions = None if self.learn_to is None else Versions(self.learn_to, keep_versions, pinned=pinned)
        self._preserved = False
        self._lock = threading.Condition()
        self._open: str | None = None
        self._records: OrderedDict[str, tuple[dict[str, Any] | None, int]] = OrderedDict()
        self._record_bytes = 0
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._told: OrderedDict[str, None] = OrderedDict()        # learnt once: never again
        # Outcomes waiting for their episode: label, since. Those of episodes never seen, in
        # arrival order (they expire from the front: a flood costs O(1) an outcome).
        self._waiting_unknown: OrderedDict[str, tuple[str, float]] = OrderedDict()
        self._waiting_open: dict[str, tuple[str, float]] = {}
        self._queue: deque[tuple[str, str, dict[str, Any]]] = deque()
        self._next: LearningMethod | None = None                          # for the pipeline's next episode
        self._next_id = model.model_id
        self._shapes: dict[str, tuple[int, ...]] = model.training_shapes()
        training = model.training
        self._keys: dict[str, int] = {}
        for e in (training.episodes if training is not None else []):
            self._keys[e.key] = self._keys.get(e.key, 0) + 1
        self._refused_keys: OrderedDict[str, None] = OrderedDict()   # suspect outcomes a refused refit dropped
        self._suspects: deque[dict[str, Any]] = deque(maxlen=MAX_SUSPECT_LISTED)
        self._last_gate: dict[str, Any] | None = (model.meta.get("gate") or None)
        # A refit that a stop interrupted (or that was due) runs first on the next start.
        self._since_refit = max(1, self.refit_every) if model.meta.get("refit_pending") else 0
        self._refit_running = False
        self._refit_abandoned = False
        self._last_refit_s: float | None = None
        self._refit_note: str | None = None
        self._child: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._idle = True       # the learner thread waits with nothing queued and no refit due
        self._unwritten = 0     # outcomes learnt since the last write
        self._dirty_since: float | None = None
        self._served_id = model.model_id
        self._learnt_id = model.model_id
        self._status_model: dict[str, Any] = {}
        self._set_status_model(model)

    # -- the pipeline thread ---------------------------------------------------------------
    def episode_opened(self, episode: str) -> None:
        with self._lock:
            self._open = episode
            self._remember(self._seen, episode)
            old = self._records.pop(episode, None)     # the same id begun anew replaces it
            if old is not None:
                self._record_bytes -= old[1]
            told = self._waiting_unknown.pop(episode, None)
            if told is not None:                       # its outcome came before its start
                self._waiting_open[episode] = told

    def episode_closed(self, episode: str, data: dict[str, Any] | None) -> None:
        with self._lock:
            if self._open == episode:
                self._open = None
            waiting = self._waiting_open.pop(episode, None) or self._waiting_unknown.pop(episode, None)
            if waiting is not None:
                if data is None:
                    self._reject("not_recorded", episode=episode)
                else:
                    self._enqueue(episode, waiting[0], data)
                return
            if episode in self._told:
                return
            nbytes = 0 if data is None else int(sum(a.nbytes for a in data.values()))
            self._records[episode] = (data, nbytes)
            self._record_bytes += nbytes
            while self._records and (len(self._records) > self.hold_episodes
                                     or self._record_bytes > self.hold_bytes):
                _, (_, n) = self._records.popitem(last=False)
                self._record_bytes -= n
                self.counters.expired += 1

    def take_model(self) -> tuple[LearningMethod, str] | None:
        """The newest learnt model and its model_id (hashed on the learner's thread, not
        here), once; None: keep the one in use."""
        with self._lock:
            m, self._next = self._next, None
            if m is None:
                return None
            self._served_id = self._next_id
            return m, self._next_id

    # -- Zenoh's thread --------------------------------------------------------------------
    def offer_wire(self, payload: bytes) -> None:
        """An outcome message: validate, bind to its episode; never learns here."""
        with self._lock:
            self.counters.outcomes += 1
            self._expire_unknown(self.clock())      # a flood expires itself, a refit or not
            try:
                msg = check_outcome(payload)
            except WireError as exc:
                self._reject("wire", error=str(exc))
                return
            episode, label = msg["episode"], msg["label"]
            if label not in self.learn_actions:
                self._reject("label_not_allowed", episode=episode, label=label,
                             allowed=",".join(sorted(self.learn_actions)))
                return
            if episode in self._told or episode in self._waiting_open or episode in self._waiting_unknown:
                self._reject("duplicate", episode=episode, label=label)
                return
            if episode in self._records:
                data, n = self._records.pop(episode)
                self._record_bytes -= n
                if data is None:
                    self._remember(self._told, episode)
                    self._reject("not_recorded", episode=episode)
                else:
                    self._enqueue(episode, label, data)
            elif episode == self._open or episode not in self._seen:
                # Open: learnt when it ends. Never seen: its start may still be on its way
                # (Zenoh does not order keys); it gets unknown_grace_s to appear.
                if len(self._waiting_open) + len(self._waiting_unknown) >= self.max_waiting:
                    self._reject("waiting_full", episode=episode, max_waiting=self.max_waiting)
                    return
                (self._waiting_open if episode == self._open else self._waiting_unknown)[episode] = (label, self.clock())
                self._remember(self._told, episode)
            else:
                self._reject("no_longer_held", episode=episode, label=label)

    # -- the learner's thread --------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="flexstate-learner", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Learn what is queued and write it; a refit in progress is abandoned (its child
        terminated) and, like one that was due, marked ``refit_pending`` in the file, so the
        next start refits first; reject what still waits (``shutdown``). Bounded: the
        learner thread gets ``timeout`` seconds (one write of the file)."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        child = self._child
        if child is not None:
            child.terminate()
        if self._thread is not None:
            self._thread.join(timeout)
        with self._lock:
            for waiting in (self._waiting_open, self._waiting_unknown):
                for episode in list(waiting):
                    waiting.pop(episode)
                    self._reject("shutdown", episode=episode)

    def _run(self) -> None:
        while True:
            with self._lock:
                if not self._queue and not self._stop.is_set():
                    self._idle = True
                    self._lock.wait(0.1)
                self._idle = not self._queue
                items = list(self._queue)
                self._queue.clear()
                self._expire_pending()
            changed = self._learn(items)
            if changed:
                self._offer(self.model, learnt=changed)
            if self._stop.is_set():
                self._finish()
                return
            self._maybe_write()
            if self._refit_due():
                try:
                    self._refit()
                except Exception as exc:  # noqa: BLE001 - learning goes on with the model serving
                    with self._lock:
                        self.counters.refit_failures += 1
                    event(logging.ERROR, "refit_failed", error=f"{type(exc).__name__}: {exc}")

    def _finish(self) -> None:
        """At stop: mark a refit that was running or due as pending, and write."""
        if self._refit_abandoned or self._refit_due():
            self.model = copy.copy(self.model)
            self.model.meta = {**self.model.meta, "refit_pending": True}
            self._dirty()
            event(logging.INFO, "refit_pending", reason="the daemon stopped before the refit was done",
                  model_id=self.model.model_id)
        self._maybe_write(force=True)

    def _episode_key(self, data: dict[str, Any]) -> str:
        return episode_key({k: np.asarray(data[k]).reshape(-1, *tail) for k, tail in self._shapes.items()})

    def _learn(self, items: list[tuple[str, str, dict[str, Any]]]) -> int:
        """Fold the queued episodes into the learner's model; the number learnt (counted in
        ``learnt`` once the model is offered, so a status that shows it has it served next)."""
        changed = 0
        for episode, label, data in items:
            try:
                key = self._episode_key(data)
                if key in self._keys or key in self._refused_keys:
                    with self._lock:
                        self._reject("duplicate_content", episode=episode, label=label)
                    continue
                suspect, answer, prob = is_suspect(self.model, data, label)
                model = self.model.learn(data, label, suspect=suspect)
                kept, dropped = model.training.capped(self.keep_per_action)
                if dropped:
                    model.training = kept
                    for e in dropped:
                        k = e.key
                        self._keys[k] -= 1
                        if not self._keys[k]:
                            del self._keys[k]
            except Exception as exc:  # noqa: BLE001 - a bad record must not end learning
                with self._lock:
                    self._reject("learn_failed", episode=episode, error=f"{type(exc).__name__}: {exc}")
                continue
            self.model = model
            self._keys[key] = self._keys.get(key, 0) + 1
            changed += 1
            self._since_refit += 1
            self._dirty()
            with self._lock:
                self.counters.kept_dropped += len(dropped)
                if suspect:
                    self.counters.suspect += 1
                    self._suspects.append({"episode": episode, "label": label, "answer": answer,
                                           "probability": round(prob, 4)})
            if suspect:
                event(logging.WARNING, "outcome_suspect", episode=episode, label=label, answer=answer,
                      probability=round(prob, 4), model_id=self.model.model_id)
            else:
                event(logging.INFO, "outcome_learnt", episode=episode, label=label, model_id=self.model.model_id)
        return changed

    def _refit_due(self) -> bool:
        if not self.refit_every or self._since_refit == 0:
            return False
        if self._since_refit >= self.refit_every:
            return True
        # A new action that just got enough episodes to be fitted joins at once.
        return bool(set(self.model.refit_actions()) - set(self.model.actions))

    def _refit(self) -> None:
        import shutil
        import tempfile

        import msgpack

        from flexstate.io.persist import save_model

        self._since_refit = 0
        sent = self.model
        folder = Path(tempfile.mkdtemp(prefix="flexstate-refit-"))
        ctx = multiprocessing.get_context("spawn")   # fork() after a Zenoh session breaks the child
        parent, child_conn = ctx.Pipe()
        proc = ctx.Process(target=_refit_child, args=(child_conn,), name="flexstate-refit", daemon=True)
        t0 = time.monotonic()
        with self._lock:
            self._refit_running = True
        result: bytes | None = None
        error = None
        try:
            save_model(sent, folder / "model.flexmodel")   # written piece by piece (persist)
            proc.start()
            child_conn.close()
            self._child = proc
            parent.send_bytes(f"{folder / 'model.flexmodel'}\n{self.gate_tolerance}".encode())
            while not self._stop.is_set():
                if parent.poll(0.1):
                    result = parent.recv_bytes()
                    break
                if not proc.is_alive() and not parent.poll(0):
                    error = f"the refit process ended with code {proc.exitcode}"
                    break
                with self._lock:
                    self._expire_pending()       # waiting outcomes age out during a refit too
                self._maybe_write()
        except (OSError, EOFError) as exc:
            error = f"{type(exc).__name__}: {exc}"
        finally:
            self._child = None
            proc.join(1.0)
            if proc.is_alive():
                proc.terminate()
            parent.close()
            shutil.rmtree(folder, ignore_errors=True)
            with self._lock:
                self._refit_running = False
                self._last_refit_s = round(time.monotonic() - t0, 3)
        if self._stop.is_set():
            self._refit_abandoned = True
            return
        if error is None and result is not None and result.startswith(b"ERR"):
            error = result[3:].decode(errors="replace")
        if error is not None or result is None:
            with self._lock:
                self.counters.refit_failures += 1
            event(logging.ERROR, "refit_failed", error=error)
            return
        if not result:
            with self._lock:
                self.counters.refits_skipped += 1
                self._refit_note = "too few episodes per action (or fewer than the model was fitted on)"
            event(logging.INFO, "refit_skipped", reason=self._refit_note, model_id=self.model.model_id)
            self._clear_pending()
            return
        self._judged(sent, msgpack.unpackb(result))

    def _judged(self, sent: LearningMethod, doc: dict[str, Any]) -> None:
        """Serve a refit the gate passed; keep one it refused aside."""
        from flexstate.io.persist import model_from_bytes

        new = model_from_bytes(doc["model"], "refitted model")
        new.training = sent.training.with_fitted(doc["fitted"])
        verdict = doc["verdict"]
        estimates = dict(current=verdict["current"], candidate=verdict["candidate"], n=verdict["n"],
                         n_trusted=verdict["n_trusted"], n_told=verdict["n_told"], n_suspect=verdict["n_suspect"])
        with self._lock:
            self._last_gate = {**verdict, "model_id": new.model_id, "learnt_from": sent.model_id}
            self._refit_note = None
        if verdict["passed"]:
            new.meta = {k: v for k, v in new.meta.items() if k != "refit_pending"}
            new.meta["gate"] = self._last_gate
            event(logging.INFO, "refitted", model_id=new.model_id, learnt_from=sent.model_id,
                  seconds=self._last_refit_s, actions=",".join(new.actions), **estimates)
            self.model = new
            self._dirty()
            self._maybe_write(force=True, version=True)
            self._offer(new)
            # Counted once written and offered: a status that shows the refit shows its model too.
            with self._lock:
                self.counters.refits += 1
            return
        # Refused: the model serving goes on, and says so in its file.
        with self._lock:
            self.counters.refits_refused += 1
        aside = None
        if self.versions is not None:
            try:
                aside = str(self.versions.refused(new))
            except OSError as exc:
                _rl(logging.ERROR, "model_write_failed", "refused", path=str(self.versions.folder), error=str(exc))
        event(logging.WARNING, "refit_refused", reason=verdict["reason"], candidate_id=new.model_id,
              model_id=sent.model_id, kept_aside=aside, **estimates)
        kept = copy.copy(sent)
        # The suspect outcomes the refused refit learnt leave the kept set (the file kept
        # aside has them), or every later refit would learn them again; they stay known, so
        # the same content told again is a duplicate.
        training = sent.training
        drop = [e for e in training.episodes if e.online and e.suspect]
        if drop:
            kept.training = type(training)([e for e in training.episodes if not (e.online and e.suspect)])
            for e in drop:
                k = e.key
                self._keys[k] -= 1
                if not self._keys[k]:
                    del self._keys[k]
                self._remember(self._refused_keys, k)
        kept.meta = {k: v for k, v in sent.meta.items() if k != "refit_pending"}
        kept.meta["refits_refused"] = int(sent.meta.get("refits_refused", 0)) + 1
        kept.meta["last_refused"] = {**self._last_gate, "kept_aside": aside, "at": time.time()}
        self.model = kept
        self._set_status_model(kept)
        self._dirty()
        self._maybe_write(force=True)

    def _clear_pending(self) -> None:
        if self.model.meta.get("refit_pending"):
            self.model = copy.copy(self.model)
            self.model.meta = {k: v for k, v in self.model.meta.items() if k != "refit_pending"}
            self._dirty()

    def _offer(self, model: LearningMethod, learnt: int = 0) -> None:
        """Offer ``model`` to the pipeline (served from its next episode)."""
        model_id = model.model_id
        with self._lock:
            self._next, self._next_id = model, model_id
            self.counters.learnt += learnt
            self._learnt_id = model_id
        self._set_status_model(model)

    def _dirty(self) -> None:
        self._unwritten += 1
        if self._dirty_since is None:
            self._dirty_since = self.clock()

    def _maybe_write(self, *, force: bool = False, version: bool = False) -> None:
        """Write the learner's model to --learn-to when a batch is due (``write_every``
        outcomes or ``write_s`` seconds since the first unwritten one), or ``force``;
        ``version``: also keep it as the next numbered version (a served refit)."""
        if self.learn_to is None or not self._unwritten or self._dirty_since is None:
            return
        if not (force or self._unwritten >= self.write_every or self.clock() - self._dirty_since >= self.write_s):
            return
        from flexstate.io.persist import save_model

        assert self.versions is not None
        try:
            if not self._preserved:
                # Never lose the file about to be replaced (the model the daemon started
                # from, when --learn-to names it): it becomes a version first.
                self.versions.preserve()
                self._preserved = True
            number = None
            if version:
                number = self.versions.next_number()
                self.model.meta["version"] = number
            save_model(self.model, self.learn_to)
            if number is not None:
                self.versions.add(number)
                event(logging.INFO, "version_written", version=number, model_id=self.model.model_id,
                      path=str(self.versions.folder / f"v{number:04d}.flexmodel"))
        except OSError as exc:
            with self._lock:
                self.counters.write_errors += 1
            _rl(logging.ERROR, "model_write_failed", "write", path=str(self.learn_to), error=str(exc))
            self._dirty_since = self.clock()       # retried after write_s, not at once
            return
        self._unwritten, self._dirty_since = 0, None
        with self._lock:
            self.counters.written += 1

    def _set_status_model(self, model: LearningMethod) -> None:
        training = model.training
        counts = episode_counts(model.meta, training)
        st = {"counts": counts, "actions": tuple(model.actions),
              "lineage": (model.meta.get("learnt_from"), len(model.meta.get("lineage") or [])),
              "kept": 0 if training is None else len(training),
              "fitted": None if training is None else training.n_fitted(),
              "refit_pending": bool(model.meta.get("refit_pending")),
              "version": model.meta.get("version")}
        with self._lock:
            self._status_model = st

    # -- helpers (called with the lock held) ------------------------------------------------
    def _enqueue(self, episode: str, label: str, data: dict[str, Any]) -> None:
        self._remember(self._told, episode)
        if len(self._queue) >= MAX_QUEUE:
            self._reject("queue_full", episode=episode)
            return
        self._queue.append((episode, label, data))
        self._idle = False
        self._lock.notify_all()

    def _expire_unknown(self, now: float) -> None:
        w = self._waiting_unknown
        while w:
            episode, (_, since) = next(iter(w.items()))
            if now - since < self.unknown_grace_s:
                break
            w.popitem(last=False)
            self._told.pop(episode, None)     # never seen: not told either
            self._reject("unknown_episode", episode=episode)

    def _expire_pending(self) -> None:
        now = self.clock()
        self._expire_unknown(now)
        for episode, (_, since) in list(self._waiting_open.items()):
            if now - since >= self.outcome_wait_s:
                self._waiting_open.pop(episode)
                self._reject("not_ended", episode=episode, waited_s=round(now - since, 3))

    def _reject(self, reason: str, **fields: Any) -> None:
        r = self.counters.rejected
        r[reason] = r.get(reason, 0) + 1
        _rl(logging.WARNING, "outcome_rejected", reason, **fields)

    @staticmethod
    def _remember(ids: OrderedDict[str, None], episode: str) -> None:
        ids[episode] = None
        ids.move_to_end(episode)
        while len(ids) > MAX_IDS:
            ids.popitem(last=False)

    # -- status ----------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        versions = [] if self.versions is None else [n for n, _ in self.versions.numbered("v")]
        with self._lock:
            c = self.counters
            sm = self._status_model
            training, online = sm["counts"]
            fit = set(sm["actions"])
            held = {a: n for a, n in training.items() if a not in fit}   # a new action not yet fitted
            return {
                "enabled": True, "learn_to": None if self.learn_to is None else str(self.learn_to),
                "refit_every": self.refit_every, "learn_actions": sorted(self.learn_actions),
                "keep_per_action": self.keep_per_action,
                "outcomes": c.outcomes, "learnt": c.learnt, "rejected": sum(c.rejected.values()),
                "rejected_reasons": dict(c.rejected), "expired": c.expired, "held_episodes": len(self._records),
                "held_bytes": self._record_bytes,
                "waiting_outcomes": len(self._waiting_open) + len(self._waiting_unknown),
                "max_waiting": self.max_waiting, "queued": len(self._queue),
                "suspect": c.suspect, "suspect_outcomes": list(self._suspects), "kept_dropped": c.kept_dropped,
                "refits": c.refits, "refits_refused": c.refits_refused, "refits_skipped": c.refits_skipped,
                "refit_failures": c.refit_failures, "refit_running": self._refit_running,
                "idle": self._idle and not self._queue and not self._refit_running,
                "last_refit_s": self._last_refit_s, "refit_note": self._refit_note, "last_gate": self._last_gate,
                "since_refit": self._since_refit, "refit_pending": sm["refit_pending"],
                "written": c.written, "write_errors": c.write_errors, "unwritten": self._unwritten,
                "versions": versions, "version": sm["version"],
                "kept_episodes": sm["kept"], "fitted_episodes": sm["fitted"],
                "training_episodes": training, "online_episodes": online, "held_actions": held,
                "model_id": self._served_id, "learnt_model_id": self._learnt_id,
                "learnt_from": sm["lineage"][0], "lineage_length": sm["lineage"][1],
            }
