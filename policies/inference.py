"""Fast greedy inference: one policy step (encoder of the moved source + both heads, no value head)
as a traced TorchScript graph.

At batch size 1 the network is small enough that PyTorch's per-module Python overhead costs more
than the arithmetic; tracing the step removes most of it (about 1.0 -> 0.65 ms per step on this
2-core CPU). The traced graph is frozen (``torch.jit.freeze``: the weights become constants of
the graph, about 0.9x its time); it runs the same ATen operations on the same weights, so its
logits equal the eager module's exactly and episodes take the same actions (tested). A change of
the weights in place drops the graphs (:meth:`GreedyStep._check_weights`). Graphs are traced once
per input shape; :meth:`GreedyStep.for_policy` shares them between every registrar of one (cached)
policy, so the tracing is paid once per process and input shape, not per registrar.

Tracing both graphs costs ~0.14 s and saves ~5 ms per registration (~40 graph calls), so it pays
only after ~28 registrations. A shape is therefore run eagerly for its first ``trace_after`` calls
(:data:`TRACE_AFTER`, 2-3 registrations) and traced then: a process that makes one estimate (the
``artpose estimate`` command) does not trace, a benchmark traces in its third registration or so.
"""
from __future__ import annotations

import logging
import warnings
import weakref

import torch
from torch import nn

from policies.model import ReaperPolicy

__all__ = ["GreedyStep", "TRACE_AFTER"]

log = logging.getLogger(__name__)

TRACE_AFTER = 100
"""eager calls of an input shape before it is traced (~40 per registration)."""


class _EncodeModule(nn.Module):
    def __init__(self, policy: ReaperPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, source, *flat_idx):
        idx = [(flat_idx[i], flat_idx[i + 1]) for i in range(0, len(flat_idx), 2)] or None
        return self.policy.encode(source, idx)[0]


class _HeadsModule(nn.Module):
    def __init__(self, policy: ReaperPolicy, with_residual: bool):
        super().__init__()
        self.policy, self.with_residual = policy, with_residual

    def forward(self, source_features, target_features, level, residual):
        out = self.policy.heads_from_features(source_features, target_features, level,
                                              residual if self.with_residual else None, with_value=False)
        return out.rotation_logits, out.translation_logits


class _Traced:
    """A module run as traced graphs, one per input shape, each traced at its ``after + 1``-th call
    (eagerly before, and when tracing is off or fails)."""

    def __init__(self, module: nn.Module, trace: bool, after: int = 0):
        self.module, self.trace, self.after = module.eval(), trace, int(after)
        self.graphs: dict[tuple, torch.jit.ScriptModule] = {}
        self.calls: dict[tuple, int] = {}  # eager calls so far of the shapes not traced yet

    def __call__(self, *args):
        if not self.trace:
            return self.module(*args)
        key = tuple(tuple(a.shape) for a in args)
        graph = self.graphs.get(key)
        if graph is None:
            calls = self.calls.get(key, 0)
            if calls < self.after:
                self.calls[key] = calls + 1
                return self.module(*args)
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # TracerWarnings about constants
                    graph = torch.jit.freeze(torch.jit.trace(self.module, args, check_trace=False))
            except Exception as err:  # noqa: BLE001 - tracing is an optimisation only
                log.warning("tracing the policy step failed (%s); running it eagerly", err)
                self.trace = False
                return self.module(*args)
            self.graphs[key] = graph
            self.calls.pop(key, None)
        return graph(*args)

    def clear(self) -> None:
        """Forget the graphs (traced again, after ``after`` more eager calls per shape)."""
        self.graphs.clear()
        self.calls.clear()


class GreedyStep:
    """``step(source, idx, target_features, level, residual) -> (rotation_logits, translation_logits)``,
    also in two halves: ``encode(source, idx)`` (the moved source's embedding) and
    ``heads(source_features, target_features, level, residual)``, so that a step at an unchanged
    pose (after a stop, only the level moves on) reuses the embedding. Both halves are traced
    separately; together they run the same operations as the eager network, with the same logits.

    ``trace=False`` (or a failed trace) runs the eager modules instead; ``trace_after``: eager calls
    of an input shape before it is traced (0: at once). Use under ``torch.inference_mode()`` /
    ``no_grad``; building one puts ``policy`` in eval mode.
    """

    def __init__(self, policy: ReaperPolicy, trace: bool = True, trace_after: int = TRACE_AFTER):
        self.policy = policy
        self._encode = _Traced(_EncodeModule(policy), trace, trace_after)
        self._heads = _Traced(_HeadsModule(policy, bool(policy.config.residual)), trace, trace_after)
        self._parameters = list(policy.parameters())
        self._weights = self._weight_versions()

    def _weight_versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self._parameters)

    def _check_weights(self) -> None:
        """The graphs are frozen (the weights are constants in them): drop them once any weight of the
        policy changed in place (an optimiser step, ``load_state_dict``), so no stale graph runs."""
        versions = self._weight_versions()
        if versions != self._weights:
            self._encode.clear()
            self._heads.clear()
            self._weights = versions

    @property
    def trace(self) -> bool:
        return self._encode.trace and self._heads.trace

    @classmethod
    def for_policy(cls, policy: ReaperPolicy) -> "GreedyStep":
        """The traced step shared by every user of ``policy``. The entry holds the policy itself, so
        a policy that got one stays in memory (as :func:`policies.checkpoint.load_policy`'s cache
        keeps loaded checkpoints anyway)."""
        step = _SHARED.get(policy)
        if step is None:
            step = _SHARED[policy] = cls(policy)
        return step

    def encode(self, source: torch.Tensor, idx: list | None) -> torch.Tensor:
        """Every episode embeds its target first, so the weights are checked here, once per episode
        (or step) and not once per heads call."""
        self._check_weights()
        return self._encode(source, *[t for pair in (idx or []) for t in pair])

    def heads(self, source_features: torch.Tensor, target_features: torch.Tensor, level: torch.Tensor,
              residual: torch.Tensor | None):
        if residual is None:
            residual = source_features.new_zeros(1)
        return self._heads(source_features, target_features, level, residual)

    def __call__(self, source: torch.Tensor, idx: list | None, target_features: torch.Tensor,
                 level: torch.Tensor, residual: torch.Tensor | None):
        return self.heads(self.encode(source, idx), target_features, level, residual)


_SHARED: "weakref.WeakKeyDictionary[ReaperPolicy, GreedyStep]" = weakref.WeakKeyDictionary()
