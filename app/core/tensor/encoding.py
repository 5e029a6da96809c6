"""The plan tensors (paper Def. 6): the hard one-hot and the soft action tensor, (N, T, K) = agents x
timesteps x actions.

A joint plan is an int array ``actions`` of shape (N, T) of indices into ``ACTIONS`` (K = 7). Tensor index ``t``
(0-based) holds the action that takes an agent from ``pos(t)`` to ``pos(t + 1)``: the paper's timestep ``t + 1``.
"""

from __future__ import annotations

import numpy as np

from app.core.domain import ACTIONS

K_ACTIONS = len(ACTIONS)


def _check_actions(actions: np.ndarray, n_actions: int) -> np.ndarray:
    a = np.asarray(actions)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"actions must be a non-empty (N, T) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"actions must be integers, got dtype {a.dtype}")
    if a.min() < 0 or a.max() >= n_actions:
        raise ValueError(f"actions must lie in [0, {n_actions}), got values in [{a.min()}, {a.max()}]")
    return a.astype(np.int64, copy=False)


def hard_tensor(actions: np.ndarray, n_actions: int = K_ACTIONS) -> np.ndarray:
    """One-hot plan tensor ``T^H(i, t, k) = 1[a_i^t = a_k]`` of shape (N, T, K)."""
    a = _check_actions(actions, n_actions)
    n, horizon = a.shape
    out = np.zeros((n, horizon, n_actions))
    out[np.arange(n)[:, None], np.arange(horizon)[None, :], a] = 1.0
    return out


def soft_tensor(actions: np.ndarray, gamma: float = 0.8, n_actions: int = K_ACTIONS) -> np.ndarray:
    r"""Soft plan tensor (paper Def. 6).

    .. math:: \mathcal{T}(i,t,k) = \gamma \, 1[a_i^t = a_k] + \frac{1-\gamma}{K-1} \, 1[a_i^t \ne a_k]

    Every fibre ``T(i, t, :)`` sums to 1.

    Raises
    ------
    ValueError
        If ``gamma`` is not in the open interval ``(1/K, 1)``.
    """
    gamma = float(gamma)
    if not (1.0 / n_actions < gamma < 1.0):
        raise ValueError(f"gamma must be in (1/K, 1) = ({1.0 / n_actions:.4f}, 1), got gamma={gamma}")
    low = (1.0 - gamma) / (n_actions - 1)
    return low + (gamma - low) * hard_tensor(actions, n_actions)


def _unfold(x: np.ndarray, mode: int) -> np.ndarray:
    return np.moveaxis(x, mode, 0).reshape(x.shape[mode], -1)
