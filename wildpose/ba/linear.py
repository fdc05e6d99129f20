"""Block-sparse linear algebra of dense BA: scattering 6x6 pose blocks and solving.

The reduced camera system of the Schur complement is assembled from lists of 6x6 blocks
with (row, column) pose-variable indices. The dense path scatters them into a
``[6P, 6P]`` matrix and solves by Cholesky (differentiable, CPU or GPU); the sparse path
builds a ``scipy.sparse`` matrix and factorises it with SuperLU, for global BA over
hundreds of keyframes (inference only: it does not propagate gradients).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch
from torch import Tensor

from ..errors import InputError

BLOCK = 6


def _flat_indices(rows: Tensor, cols: Tensor, n: int):
    # Element indices (row, col) of every entry of every 6x6 block.
    a = torch.arange(BLOCK, device=rows.device)
    r = (rows[:, None, None] * BLOCK + a[None, :, None]).expand(-1, BLOCK, BLOCK)
    c = (cols[:, None, None] * BLOCK + a[None, None, :]).expand(-1, BLOCK, BLOCK)
    return r.reshape(-1), c.reshape(-1)


def scatter_blocks_dense(num_vars: int, rows: Tensor, cols: Tensor, blocks: Tensor) -> Tensor:
    """Sum 6x6 blocks [B, 6, 6] into a dense matrix [6P, 6P] at block (rows[b], cols[b])."""
    n = num_vars * BLOCK
    r, c = _flat_indices(rows, cols, n)
    out = blocks.new_zeros(n * n)
    out = out.index_add(0, r * n + c, blocks.reshape(-1))
    return out.reshape(n, n)


def scatter_vectors(num_vars: int, idx: Tensor, vecs: Tensor) -> Tensor:
    """Sum 6-vectors [B, 6] into a vector [6P] at block idx[b]."""
    return vecs.new_zeros(num_vars, BLOCK).index_add(0, idx, vecs).reshape(-1)


def damp(H: Tensor, lm: float, ep: float) -> Tensor:
    """Levenberg-Marquardt damping: diag += ep + lm * diag."""
    d = torch.diagonal(H)
    return H + torch.diag_embed(ep + lm * d)


def solve_dense(H: Tensor, b: Tensor) -> Tensor:
    """Solve the SPD system H x = b by Cholesky (differentiable); b is [n] or [n, m]."""
    B = b[:, None] if b.dim() == 1 else b
    L, info = torch.linalg.cholesky_ex(H)
    if int(info) != 0:
        # Numerically indefinite (e.g. an unobserved pose with no damping): fall back to a
        # least-squares solve rather than returning garbage.
        x = torch.linalg.lstsq(H, B).solution
    else:
        x = torch.cholesky_solve(B, L)
    return x[:, 0] if b.dim() == 1 else x


def solve_sparse(num_vars: int, rows: Tensor, cols: Tensor, blocks: Tensor, b: Tensor,
                 lm: float, ep: float) -> Tensor:
    """Assemble the block system with scipy.sparse, damp it and solve with SuperLU; b is
    [n] or [n, m]."""
    if blocks.requires_grad:
        raise InputError("the sparse BA solver does not propagate gradients; use the dense "
                         "solver (BAConfig.solver='dense') for training")
    n = num_vars * BLOCK
    r, c = _flat_indices(rows, cols, n)
    vals = blocks.detach().reshape(-1).double().cpu().numpy()
    H = scipy.sparse.coo_matrix((vals, (r.cpu().numpy(), c.cpu().numpy())), shape=(n, n)).tocsc()
    d = H.diagonal()
    H = H + scipy.sparse.diags(ep + lm * d)
    x = scipy.sparse.linalg.splu(H.tocsc()).solve(b.detach().double().cpu().numpy())
    if not np.all(np.isfinite(x)):
        raise InputError("sparse BA solve produced non-finite values (singular system)")
    return torch.from_numpy(x).to(device=b.device, dtype=b.dtype)
