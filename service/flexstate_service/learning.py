"""On-line learning in the daemon (``flexstate serve --learn``, issue 13).

The robot controller tells the outcome of an episode on ``<prefix>/<cam>/outcome``
(``{v, episode, label, t_ns?}``); the daemon folds it into the live model and serves the new
version from the next episode on. Who does what:

- the pipeline thread records what learning needs of each episode (the episode reader's
  ``learning_data``: shapeme histograms or read-out numbers, never frames) and hands it over
  when the episode ends (``episode_opened`` / ``episode_closed``: a lock taken twice an
  episode, never per frame); it takes a new model, if one is waiting, when it opens the next
  episode (``take_model``), so an episode is scored by one model from start to end;
- Zenoh's callback thread validates an outcome and binds it to its episode
  (``offer_wire``): an ended episode's record goes into the learning queue, an open
  episode's outcome waits for its end; it never learns itself;
- the learner's own thread applies what is queued (``model.learn``: the paper's count
  update, a few hundred microseconds; flex keeps the episode), writes every new version to
  ``--learn-to`` atomically, and after every ``--refit-every`` learnt episodes refits the
  whole model in a child process (spawned, at nice 19: a refit is seconds of numpy and
  Python, which in a thread would hold the GIL against the frame path), then swaps it in.

Kept for learning: the ended episodes not yet told, the last ``keep_episodes`` (256) and at
most ``keep_bytes`` of them; an older one expires (counted). Every outcome that cannot be
learnt is counted by reason and logged, and changes nothing:
``wire`` (undecodable, empty or over-long label or id), ``label_not_allowed`` (outside
``--learn-actions``), ``duplicate`` (an episode already told: learnt once),
``unknown_episode`` (never seen, after a grace for a start still on its way),
``no_longer_held`` (seen, expired), ``not_ended`` (its episode did not end within
``outcome_wait_s``), ``not_recorded`` (no processed frame, or longer than the record
holds), ``queue_full``, ``learn_failed``, ``shutdown`` (still waiting when the daemon stopped).
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flexstate.learning import episode_counts
from flexstate.method import Method
from flexstate_clients.wire import WireError, check_outcome
from flexstate_service.logs import RateLimitedLog, event

__all__ = ["Learner", "LearnCounters", "REJECT_REASONS"]

_rl = RateLimitedLog()
REJECT_REASONS = ("wire", "label_not_allowed", "duplicate", "unknown_episode", "no_longer_held", "not_ended",
                  "not_recorded", "queue_full", "learn_failed", "shutdown")
MAX_QUEUE = 1024          # outcomes bound to their episode, waiting for the learner thread
MAX_IDS = 65_536          # episode ids remembered as seen / learnt (for the reasons above)


@dataclass
class LearnCounters:
    outcomes: int = 0             # outcome messages received
    learnt: int = 0               # episodes folded into the model
    rejected: dict[str, int] = field(default_factory=dict)
    expired: int = 0              # ended episodes dropped from the store untold (bounded)
    refits: int = 0
    refits_skipped: int = 0       # a refit that could not run (too few episodes per action)
    refit_failures: int = 0
    written: int = 0              # model versions written to --learn-to
    write_errors: int = 0


def _refit_child(conn: Any) -> None:
    """In a spawned child process: the path of a model file in, the refitted model's bytes
    without its training episodes (the parent has them) out, b"" for none, b"ERR..." on error.
    Only small things cross: a model with megabytes of episodes packed or unpacked in the
    daemon holds the GIL against the frame path for milliseconds."""
    import os

    try:
        os.nice(19)
    except OSError:
        pass
    from threadpoolctl import threadpool_limits

    from flexstate.persist import load_model, model_bytes

    threadpool_limits(1)
    path = conn.recv_bytes().decode()
    try:
        new = load_model(path).refit()  # type: ignore[attr-defined]
        if new is not None:
            new.training = None
        conn.send_bytes(b"" if new is None else model_bytes(new))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which counts it
        conn.send_bytes(b"ERR" + f"{type(exc).__name__}: {exc}".encode()[:2000])
    conn.close()


class Learner:
    """Parameters
    ----------
    model : the served model at the start; learn_to : file to write every version to, or None;
    refit_every : refit after this many learnt episodes (0: never); learn_actions : the labels
    accepted (None: any); keep_episodes / keep_bytes : bound on the ended episodes kept
    untold; outcome_wait_s : how long an outcome waits for its open episode's end;
    unknown_grace_s : how long an outcome for an unseen episode waits for its start.
    """

    def __init__(self, model: Method, *, learn_to: str | Path | None = None, refit_every: int = 10,
                 learn_actions: tuple[str, ...] | None = None, keep_episodes: int = 256,
                 keep_bytes: int = 64 << 20, outcome_wait_s: float = 30.0, unknown_grace_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.model = model                  # the learner's current version (its thread only)
        self.learn_to = None if learn_to is None else Path(learn_to)
        self.refit_every = int(refit_every)
        self.learn_actions = None if learn_actions is None else frozenset(learn_actions)
        self.keep_episodes = int(keep_episodes)
        self.keep_bytes = int(keep_bytes)
        self.outcome_wait_s = outcome_wait_s
        self.unknown_grace_s = unknown_grace_s
        self.clock = clock
        self.counters = LearnCounters()
        self._lock = threading.Condition()
        self._open: str | None = None
        self._records: OrderedDict[str, tuple[dict[str, Any] | None, int]] = OrderedDict()
        self._record_bytes = 0
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._told: OrderedDict[str, None] = OrderedDict()        # learnt once: never again
        self._pending: dict[str, tuple[str, float]] = {}          # outcome waiting: label, since
        self._queue: deque[tuple[str, str, dict[str, Any]]] = deque()
        self._next: Method | None = None                          # for the pipeline's next episode
        self._next_id = model.model_id
        self._since_refit = 0
        self._refit_running = False
        self._refit_started = 0.0
        self._last_refit_s: float | None = None
        self._refit_note: str | None = None
        self._child: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._idle = True       # the learner thread waits with nothing queued and no refit due
        self._served_id = model.model_id
        self._learnt_id = model.model_id
        self._status_counts = episode_counts(model.meta, getattr(model, "training", None))
        self._status_actions = tuple(model.actions)
        self._lineage = (model.meta.get("learnt_from"), len(model.meta.get("lineage") or []))

    # -- the pipeline thread ---------------------------------------------------------------
    def episode_opened(self, episode: str) -> None:
        with self._lock:
            self._open = episode
            self._remember(self._seen, episode)
            old = self._records.pop(episode, None)     # the same id begun anew replaces it
            if old is not None:
                self._record_bytes -= old[1]

    def episode_closed(self, episode: str, data: dict[str, Any] | None) -> None:
        with self._lock:
            if self._open == episode:
                self._open = None
            waiting = self._pending.pop(episode, None)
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
            while self._records and (len(self._records) > self.keep_episodes
                                     or self._record_bytes > self.keep_bytes):
                _, (_, n) = self._records.popitem(last=False)
                self._record_bytes -= n
                self.counters.expired += 1

    def take_model(self) -> tuple[Method, str] | None:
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
            try:
                msg = check_outcome(payload)
            except WireError as exc:
                self._reject("wire", error=str(exc))
                return
            episode, label = msg["episode"], msg["label"]
            if self.learn_actions is not None and label not in self.learn_actions:
                self._reject("label_not_allowed", episode=episode, label=label)
                return
            if episode in self._told or episode in self._pending:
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
                self._pending[episode] = (label, self.clock())
                self._remember(self._told, episode)
            else:
                self._reject("no_longer_held", episode=episode, label=label)

    # -- the learner's thread --------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="flexstate-learner", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Learn what is queued, write it, reject what still waits (``shutdown``); a refit in
        progress is abandoned (its child terminated)."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        child = self._child
        if child is not None:
            child.terminate()
        if self._thread is not None:
            self._thread.join(timeout)
        with self._lock:
            for episode in list(self._pending):
                self._pending.pop(episode)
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
                self._publish(self.model, learnt=changed)
            if self._stop.is_set():
                return
            if self._refit_due():
                self._refit()

    def _learn(self, items: list[tuple[str, str, dict[str, Any]]]) -> int:
        """Fold the queued episodes into the learner's model; the number learnt (counted in
        ``learnt`` once the model is offered, so a status that shows it has it served next)."""
        changed = 0
        for episode, label, data in items:
            try:
                self.model = self.model.learn(data, label)  # type: ignore[attr-defined]
            except Exception as exc:  # noqa: BLE001 - a bad record must not end learning
                with self._lock:
                    self._reject("learn_failed", episode=episode, error=f"{type(exc).__name__}: {exc}")
                continue
            changed += 1
            self._since_refit += 1
            event(logging.INFO, "outcome_learnt", episode=episode, label=label, model_id=self.model.model_id)
        return changed

    def _refit_due(self) -> bool:
        if not self.refit_every or self._since_refit == 0:
            return False
        if self._since_refit >= self.refit_every:
            return True
        # A new action that just got enough episodes to be fitted joins at once.
        ready = getattr(self.model, "refit_actions", None)
        return ready is not None and bool(set(ready()) - set(self.model.actions))

    def _refit(self) -> None:
        import shutil
        import tempfile

        from flexstate.persist import model_from_bytes, save_model

        self._since_refit = 0
        sent = self.model
        folder = Path(tempfile.mkdtemp(prefix="flexstate-refit-"))
        ctx = multiprocessing.get_context("spawn")   # fork() after a Zenoh session breaks the child
        parent, child_conn = ctx.Pipe()
        proc = ctx.Process(target=_refit_child, args=(child_conn,), name="flexstate-refit", daemon=True)
        t0 = time.monotonic()
        with self._lock:
            self._refit_running, self._refit_started = True, t0
        result: bytes | None = None
        error = None
        try:
            save_model(sent, folder / "model.flexmodel")   # written piece by piece (persist)
            proc.start()
            child_conn.close()
            self._child = proc
            parent.send_bytes(str(folder / "model.flexmodel").encode())
            while not self._stop.is_set():
                if parent.poll(0.1):
                    result = parent.recv_bytes()
                    break
                if not proc.is_alive() and not parent.poll(0):
                    error = f"the refit process ended with code {proc.exitcode}"
                    break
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
            return
        new = model_from_bytes(result, "refitted model")
        new.training = getattr(sent, "training", None)  # type: ignore[attr-defined]
        with self._lock:
            self.counters.refits += 1
            self._refit_note = None
        event(logging.INFO, "refitted", model_id=new.model_id, learnt_from=self.model.model_id,
              seconds=self._last_refit_s, actions=",".join(new.actions))
        self.model = new
        self._publish(new)

    def _publish(self, model: Method, learnt: int = 0) -> None:
        """Offer ``model`` to the pipeline and write it to --learn-to."""
        counts = episode_counts(model.meta, getattr(model, "training", None))
        model_id = model.model_id
        with self._lock:
            self._next, self._next_id = model, model_id
            self.counters.learnt += learnt
            self._status_counts = counts
            self._status_actions = tuple(model.actions)
            self._lineage = (model.meta.get("learnt_from"), len(model.meta.get("lineage") or []))
            self._learnt_id = model_id
        if self.learn_to is None:
            return
        from flexstate.persist import save_model

        try:
            save_model(model, self.learn_to)
        except OSError as exc:
            with self._lock:
                self.counters.write_errors += 1
            _rl(logging.ERROR, "model_write_failed", "write", path=str(self.learn_to), error=str(exc))
            return
        with self._lock:
            self.counters.written += 1

    # -- helpers (called with the lock held) ------------------------------------------------
    def _enqueue(self, episode: str, label: str, data: dict[str, Any]) -> None:
        self._remember(self._told, episode)
        if len(self._queue) >= MAX_QUEUE:
            self._reject("queue_full", episode=episode)
            return
        self._queue.append((episode, label, data))
        self._idle = False
        self._lock.notify_all()

    def _expire_pending(self) -> None:
        now = self.clock()
        for episode, (_, since) in list(self._pending.items()):
            if episode == self._open:
                if now - since >= self.outcome_wait_s:
                    self._pending.pop(episode)
                    self._reject("not_ended", episode=episode, waited_s=round(now - since, 3))
            elif episode not in self._seen and now - since >= self.unknown_grace_s:
                self._pending.pop(episode)
                self._told.pop(episode, None)     # never seen: not told either
                self._reject("unknown_episode", episode=episode)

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
        with self._lock:
            c = self.counters
            training, online = self._status_counts
            held = {}
            fit = set(self._status_actions)
            for a, n in training.items():
                if a not in fit:
                    held[a] = n       # a new action kept, not yet fitted (flex: until 2 episodes)
            return {
                "enabled": True, "learn_to": None if self.learn_to is None else str(self.learn_to),
                "refit_every": self.refit_every,
                "learn_actions": None if self.learn_actions is None else sorted(self.learn_actions),
                "outcomes": c.outcomes, "learnt": c.learnt, "rejected": sum(c.rejected.values()),
                "rejected_reasons": dict(c.rejected), "expired": c.expired, "held_episodes": len(self._records),
                "held_bytes": self._record_bytes, "waiting_outcomes": len(self._pending),
                "queued": len(self._queue), "refits": c.refits, "refits_skipped": c.refits_skipped,
                "refit_failures": c.refit_failures, "refit_running": self._refit_running,
                "idle": self._idle and not self._queue and not self._refit_running,
                "last_refit_s": self._last_refit_s, "refit_note": self._refit_note,
                "since_refit": self._since_refit, "written": c.written, "write_errors": c.write_errors,
                "training_episodes": training, "online_episodes": online, "held_actions": held,
                "model_id": self._served_id, "learnt_model_id": self._learnt_id,
                "learnt_from": self._lineage[0], "lineage_length": self._lineage[1],
            }
