"""The flex method's back-off: when the silhouettes carry nothing, the shapes answer.

The silhouette read-out (``flexstate.methods.flex.readout``) prices every time's evidence out of fold; where
no time gains anything (every weight ``q_t`` is 0) its belief stays at 1/A for the whole
episode and its final answer is a tie broken by the action's name. Then ``flexstate train``
(method flex) fits the paper's shape HMM on the same episodes and serves that instead, with
its final decision only: the paper's early rule was hardly better than chance on the same
data, so no early decision is made (abstaining is flex's answer when nothing it can measure
says more). What it gains: docs/methods.md, *Back-off*, and docs/results.md, *Small choices
in flex's code, measured*.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import numpy as np

from flexstate.config import DecisionConfig

if TYPE_CHECKING:
    from flexstate.methods.flex.flexmethod import FlexMethodModel
    from flexstate.methods.paper.classify import PaperModel

__all__ = ["BACKOFF_REASON", "NEVER", "carries_nothing", "final_only", "served"]

NEVER = 2**31 - 1     # min_frames of a rule that never fires early
BACKOFF_REASON = ("the silhouette read-out gained no evidence out of fold at any time; the paper's shape "
                  "HMM answers, final decisions only")


def carries_nothing(model: FlexMethodModel) -> bool:
    """True when no time of the read-out gained evidence out of fold (every q_t is 0)."""
    return not bool(np.any(np.asarray(model.readout.q_) > 0))


def served(still_wins: bool, flex: FlexMethodModel, backoff: bool) -> str:
    """What ``flexstate train`` (method flex) serves, and ``evaluate`` reads a split with: the
    one place of that policy. ``"still"``: a still-scene reader (``--preset static``) that
    wins out of fold; else ``"backoff"``: the paper's shape HMM, final only, where the
    silhouette read-out carries nothing and the back-off is allowed; else ``"flex"``.

    >>> served(True, None, True)
    'still'
    """
    if still_wins:
        return "still"
    return "backoff" if backoff and carries_nothing(flex) else "flex"


def final_only(paper: PaperModel, reason: str) -> PaperModel:
    """The paper model with its early rule switched off (final decisions only) and
    ``meta["backoff"]`` saying why; ``paper`` is unchanged.

    >>> NEVER > 10**9
    True
    """
    d = paper.config.decision
    out = copy.copy(paper)        # the fitted arrays are shared, never written
    out.config = paper.config.replace(decision=DecisionConfig(threshold=1.0, k=d.k, min_frames=NEVER))
    out.meta = {**paper.meta, "backoff": reason}
    return out
