"""Several learned models as one residual: each predicts some outputs from its own inputs.

The composite model of eq. (8) corrects several state rows; rows that different effects reach
need not share inputs. :class:`ResidualStack` puts learned models side by side, model i mapping
``z[inputs_i]`` to its block of the outputs, and looks to
:class:`agents.learning.composite.StepResidualDynamics` like one model with ``predict``,
``predict_J``, ``update``, ``norm_out`` and ``num_rfs`` (the fused kernels take up to two LWPR
models). Why: one LWPR on the union of the inputs fits every output's local linear model on
every input, and on the brachiator's swing-up the joint-acceleration outputs lost 50x in nMSE
when the servo inputs were added to theirs (docs/plant.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.control.types import Array

__all__ = ["ResidualStack"]


class ResidualStack:
    """Learned models side by side over one input vector z (module docstring).

    Args:
        models: Each with ``n_out``, ``predict(Z, cutoff)``, ``predict_J(Z, cutoff)``,
            ``update(Z, Y)`` and a settable ``norm_out`` (e.g.
            :class:`agents.learning.lwpr.LWPR`).
        inputs: Per model, the indices into z of its inputs.
    """

    def __init__(self, models: Sequence[Any], inputs: Sequence[Sequence[int]]) -> None:
        if not models or len(models) != len(inputs):
            raise ValueError(f"need one input set per model, got {len(models)} and {len(inputs)}")
        self.models = list(models)
        self.inputs = [np.array(ix, dtype=np.int64) for ix in inputs]
        for m, ix in zip(self.models, self.inputs, strict=True):
            if hasattr(m, "n_in") and int(m.n_in) != ix.shape[0]:
                raise ValueError(f"a model has n_in {m.n_in}, its inputs {ix.tolist()}")
        counts = [int(m.n_out) for m in self.models]
        self.n_out = sum(counts)
        self.outputs = [
            slice(a, a + c) for a, c in zip(np.cumsum([0, *counts[:-1]]), counts, strict=True)
        ]
        self.n_z = int(max(int(ix.max()) for ix in self.inputs)) + 1

    def predict(self, Z: Array, cutoff: float = 0.001) -> Array:
        """``(N, n_out)`` (``(n_out,)`` for one point ``(n_z,)``): each model's block."""
        Z = np.asarray(Z, dtype=float)
        single = Z.ndim == 1
        Zb = np.atleast_2d(Z)
        Y = np.concatenate(
            [
                np.atleast_2d(m.predict(np.ascontiguousarray(Zb[:, ix]), cutoff))
                for m, ix in zip(self.models, self.inputs, strict=True)
            ],
            axis=1,
        )
        return Y[0] if single else Y

    def predict_J(self, Z: Array, cutoff: float = 0.001) -> tuple[Array, Array]:
        """``(Y (N, n_out), J (N, n_out, n_z))``, each block's Jacobian in its input columns."""
        Z = np.asarray(Z, dtype=float)
        Y = np.empty((Z.shape[0], self.n_out))
        J = np.zeros((Z.shape[0], self.n_out, Z.shape[1]))
        for m, ix, sl in zip(self.models, self.inputs, self.outputs, strict=True):
            y, j = m.predict_J(np.ascontiguousarray(Z[:, ix]), cutoff)
            Y[:, sl] = y
            J[:, sl, ix] = j
        return Y, J

    def update(self, Z: Array, Y: Array) -> None:
        """Train each model on its inputs and its block of the targets."""
        Z, Y = np.asarray(Z, dtype=float), np.asarray(Y, dtype=float)
        for m, ix, sl in zip(self.models, self.inputs, self.outputs, strict=True):
            m.update(np.ascontiguousarray(Z[:, ix]), np.ascontiguousarray(Y[:, sl]))

    @property
    def norm_out(self) -> Array:
        """Output scales of every block, ``(n_out,)``."""
        return np.concatenate([np.broadcast_to(m.norm_out, (int(m.n_out),)) for m in self.models])

    @norm_out.setter
    def norm_out(self, value: Any) -> None:
        v = np.broadcast_to(np.asarray(value, dtype=float), (self.n_out,))
        for m, sl in zip(self.models, self.outputs, strict=True):
            m.norm_out = v[sl].copy()

    @property
    def num_rfs(self) -> Array:
        """Receptive fields per output, every block."""
        return np.concatenate([np.asarray(m.num_rfs) for m in self.models])

    def save(self, path: str | Path) -> list[Path]:
        """Each model's ``save``: the first to ``path``, model i to ``<stem>.part<i><suffix>``."""
        path = Path(path)
        out = [path] + [
            path.with_name(f"{path.stem}.part{i}{path.suffix}") for i in range(1, len(self.models))
        ]
        for m, p in zip(self.models, out, strict=True):
            m.save(p)
        return out

    def kernel_states(self) -> list[tuple[Any, ...]] | None:
        """Every model's ``kernel_state()`` for the fused kernels (``None`` if one lacks it)."""
        states = [getattr(m, "kernel_state", None) for m in self.models]
        if any(s is None for s in states):
            return None
        return [s() for s in states]  # type: ignore[misc]
