"""Grassmannian hypergraph network over detected agents (paper §3.2–3.3, Eq. 2–3).

Each agent i carries a subspace S_i ∈ Gr(k, R^n) with orthonormal basis U_i ∈ R^{n×k}.
Per round t (ℓ rounds):

    M_e   = (1/|e|) Σ_{j∈e} φ(U_j),       φ(U) = (A_t U)(A_t U)ᵀ                      (Eq. 2)
    Ū_i   = U_i + η_t Σ_{e∋i} ψ(M_e, U_i), ψ(M, U) = (I − UUᵀ) M U                      (Eq. 3)
    U_i  ← retract(Ū_i)                    (an orthonormal basis of span(Ū_i))

Why these φ, ψ: φ(U) depends on the subspace only (φ(UR) = φ(U) for orthogonal R), so M_e
is a learnable (A_t-warped) mean of the members' projectors, a point-free "hyperedge
subspace". ψ is the Riemannian gradient on Gr(k, n) of ½·tr(UᵀM_eU): each round moves S_i
toward the dominant subspace of its hyperedge, and ψ(M, UR) = ψ(M, U)R keeps the update
basis-equivariant. ψ lies in the tangent space (UᵀΨ = 0), so ŪᵀŪ = I + E with E small and
positive semi-definite: Cholesky-QR (the Q of the paper's QR with diag(R) > 0) is then
exact and stable, and the polar retraction Ū(I + E)^{-1/2} a short series in E with a proven
error bound. All of them (and Householder QR) give the same span, and every consumer of the
bases sees only the span, so they compute the same function (see layers/grassmann.py and
docs/ghn.md). The default, "auto", picks per forward whichever measured faster for its size
(``resolve_retraction``).

Factored messages: with W_j = A_t U_j and W_e = [W_j]_{j∈e} ∈ R^{n×|e|k}, M_e = W_eW_eᵀ/|e|.
M_e·U_i for all members costs 4n(|e|k)² flops per hyperedge in factored form
(W_e(W_eᵀU_e)) and 4n²|e|k in projector form (forming M_e); the cheaper one is used per
hyperedge size (factored iff |e|·k < n) and counted.

Routes: route r selects (ℓ, k) from ``GHNConfig.routes``. Weight sharing: the input map is
one (k_max, n, C) tensor whose first k columns serve route k (k-column truncation); round t
uses the same A_t on every route that runs ≥ t+1 rounds; the probes of the read-out are
shared; the step sizes η_{r,t} and the last read-out linear are per route (the read-out
statistics scale with k). A forward on route r touches only rounds 0..ℓ_r−1, the first k_r
columns and read-out r.

Read-out: r_p(U) = ‖U_iᵀ q_p‖² for P learnable probes q_p ∈ R^n (invariant to the basis of
S_i); the feature update is Linear_r((n/k)·(r(U^{(ℓ)}) − r(U^{(0)}))), added to the input (residual):
the module is the identity when message passing leaves the subspaces where they started.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from ehope.errors import ConfigError
from ehope.model.interaction import check_inputs
from ehope.model.layers.grassmann import (
    cholesky_qr_flops,
    cholesky_qr_polished_rows,
    cholesky_qr_rows,
    householder_qr_flops,
    polar_flops,
    polar_rows,
    POLAR_NOMINAL_DEGREE,
    polish_flops,
    qr_rows,
)
from ehope.model.layers.hyperedges import (
    Hyperedges,
    build_hyperedges,
    feature_key,
    radius_neighbors,
    shares_a_cell,
    spatial_order,
)


RETRACTIONS = ("auto", "polar", "cholesky", "qr")
# "auto" takes the polar retraction for a forward of at least this many agents, k ≥
# AUTO_POLAR_MIN_K and ≥ 2 CPU threads, and Cholesky-QR otherwise. Why (docs/ghn.md, measured
# on a Xeon with AVX-512 and on an AMD EPYC Zen 2, both 2 cores): the polar series is batched
# GEMMs, which use a second core, while the batched LAPACK Cholesky and triangular solve run
# one 32 × 32 matrix at a time (on the EPYC's MKL the solve gets slower with 2 threads).
# Polar ÷ Cholesky-QR latency on the deep route with 2 threads: 0.88 / 0.97 / 0.94 (Xeon) and
# 0.91 / 0.88 / 0.77 (EPYC) at L = 1024 / 4096 / 16384; on 1 thread 0.96–1.06, at L ≤ 384 and
# on the k ≤ 16 routes up to 1.14 on the Xeon, where Cholesky-QR stays.
AUTO_POLAR_MIN_AGENTS = 1024
AUTO_POLAR_MIN_K = 32


def resolve_retraction(name: str, agents: int, k: int, device: torch.device | str = "cpu",
                       threads: int | None = None) -> str:
    """The retraction a forward with ``agents`` real agents (all frames of the batch, the
    isolated ones included, as ``flops`` counts them) on a route with ``k`` columns runs:
    ``name`` itself unless it is "auto" (see AUTO_POLAR_MIN_AGENTS). ``threads`` defaults to
    torch's intra-op thread count. Off the CPU "auto" is Cholesky-QR: untimed there (no GPU
    was lent to this project)."""
    if name != "auto":
        return name
    threads = torch.get_num_threads() if threads is None else threads
    if torch.device(device).type == "cpu" and threads >= 2 and k >= AUTO_POLAR_MIN_K and agents >= AUTO_POLAR_MIN_AGENTS:
        return "polar"
    return "cholesky"


@dataclass
class GHNConfig:
    """Configuration of the Grassmannian hypergraph network and its ablations."""

    dim: int = 128  # agent feature width C
    n: int = 64  # ambient dimension of Gr(k, R^n)
    routes: tuple[tuple[int, int], ...] = ((2, 8), (4, 16), (6, 32))  # (ℓ, k) per route
    eps_s: float = 8.0  # spatial radius ε_s (m): hyperedge diameter / pairwise radius
    h_max: int = 8  # most members of a hyperedge (pairwise: most neighbours + self)
    overlap_ratio: float = 1.0  # Grassmann test: join when overlap ≥ ratio·k/n (k/n = chance)
    grassmann_passes: int = 2  # anchors tried per cell before an agent becomes a singleton
    shift_grid: bool = True  # shift the grid by half a cell on odd rounds
    probes: int = 64  # read-out probes P
    eta_init: float = 0.5  # initial step size η
    # Retraction inside the rounds: "cholesky" (Cholesky-QR: the same Q as QR with diag(R) > 0,
    # fewest FLOPs; fastest at the detector's L ≈ 128 and on the shallow routes), "polar"
    # (Ū(ŪᵀŪ)^{-1/2} by a series with a proven error bound: the same span, so the same outputs
    # to 1e-6; batched GEMMs only, no LAPACK: faster on the deep route with 2 threads at
    # L ≥ 1024; 2.2–2.6× the retraction FLOPs), "qr" (Householder with the sign fix, as the
    # paper) or "auto" (default: polar where it measured faster, Cholesky-QR elsewhere; see
    # resolve_retraction). Measured in docs/ghn.md.
    retraction: str = "auto"
    edges: str = "hyper"  # "hyper" (Eq. 2–3) or "pairwise" (radius graph, ablation d)

    def __post_init__(self) -> None:
        if self.dim <= 0 or self.n <= 0 or self.probes <= 0 or self.h_max < 1:
            raise ConfigError(f"GHNConfig: dim, n, probes must be > 0 and h_max ≥ 1, got {self}")
        if not self.routes or any(l < 1 or not 1 <= k <= self.n for l, k in self.routes):
            raise ConfigError(f"GHNConfig.routes must be (ℓ ≥ 1, 1 ≤ k ≤ n={self.n}) pairs, got {self.routes}")
        if self.eps_s <= 0:
            raise ConfigError(f"GHNConfig.eps_s must be > 0 metres, got {self.eps_s}")
        if self.retraction not in RETRACTIONS:
            raise ConfigError(f"GHNConfig.retraction must be one of {RETRACTIONS}, got {self.retraction!r}")
        if self.edges not in ("hyper", "pairwise"):
            raise ConfigError(f"GHNConfig.edges must be 'hyper' or 'pairwise', got {self.edges!r}")
        self.routes = tuple((int(l), int(k)) for l, k in self.routes)

    @property
    def max_rounds(self) -> int:
        return max(l for l, _ in self.routes)

    @property
    def max_k(self) -> int:
        return max(k for _, k in self.routes)


@dataclass
class InteractionStats:
    """What the last forward did: per-round hyperedge size histograms and the FLOPs
    counted from them (exact for that input, not the analytic bound)."""

    route: int
    agents: int
    sizes: list[dict[int, int]] = field(default_factory=list)  # per round: {size m: count}
    flops: dict[str, int] = field(default_factory=dict)
    # Polar retraction: {series degree: bases retracted with it} over all rounds (0 = the
    # Cholesky-QR fallback); empty for the other retractions.
    polar_degrees: dict[int, int] = field(default_factory=dict)
    # The retraction the rounds ran ("auto" resolved; "" when no round ran).
    retraction: str = ""
    # Agents alone in their grid cell on every grid the route uses: singletons in every round
    # by construction, so their output is their input and nothing is computed for them (they
    # are counted in ``sizes`` as hyperedges of one member).
    isolated: int = 0


def _add(tally: dict[str, int], key: str, value: int) -> None:
    tally[key] = tally.get(key, 0) + int(value)


def message_flops(n: int, k: int, m: int, edges: int) -> tuple[int, str]:
    """FLOPs of M_e·U_i for all members of ``edges`` hyperedges of size m, and the form used."""
    width = m * k
    if width < n:
        return 4 * n * width * width * edges, "factored"
    return 4 * n * n * width * edges, "projector"


def _finish(tally: dict[str, int]) -> dict[str, int]:
    tally["total"] = sum(v for key, v in tally.items() if key != "total")
    return tally


class Workspace:
    """Scratch tensors reused across tiles, rounds and forwards when autograd is off.

    Why: every round allocates multi-MB temporaries (a tile's gathered bases, W, M_e, Ū,
    Gram matrices, the round output). Fresh allocations of that size come from the OS as
    new pages, and the page faults cost ~20 % of the deep path's CPU time at L = 4096
    (system time, measured). ``get`` returns a view of a cached buffer of at least that
    size, or None with autograd on (saved tensors must not be overwritten). Not safe for
    two concurrent forwards of the same module; ``clear()`` frees the buffers."""

    def __init__(self):
        self._buffers: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor | None:
        if torch.is_grad_enabled():
            return None
        numel = math.prod(shape)
        buf = self._buffers.get(name)
        # A buffer made under torch.inference_mode is an inference tensor, which no later
        # forward outside that mode may write to (and vice versa it is fine): re-make it then.
        stale = buf is not None and buf.is_inference() and not torch.is_inference_mode_enabled()
        if buf is None or stale or buf.numel() < numel or buf.dtype != like.dtype or buf.device != like.device:
            grown = numel if buf is None or buf.dtype != like.dtype else max(numel, buf.numel() * 5 // 4)
            buf = torch.empty(grown, dtype=like.dtype, device=like.device)
            self._buffers[name] = buf
        return buf[:numel].view(shape)

    def clear(self) -> None:
        self._buffers.clear()

    def nbytes(self) -> int:
        """Bytes held between forwards (what ``clear()`` would free)."""
        return sum(buf.numel() * buf.element_size() for buf in self._buffers.values())


def _none_ws(name, shape, like):
    return None


# The first orthonormalisation runs its tiles on several Python threads (each torch op on one
# intra-op thread) when a no-grad CPU forward has at least this many (non-isolated) agents and
# torch has ≥ 2 threads. Why: its batched LAPACK Cholesky and triangular solve run one 32 × 32
# matrix at a time on one thread, so with intra-op threading the second core idles through
# them; splitting the tiles between the cores keeps both busy (the outputs are bit-identical:
# every tile is computed by the same ops on the same rows). Measured on the AMD EPYC, deep
# route, 2 threads, L = 16384: 500 → 368 ms for embedding + orthonormalisation + r(U⁽⁰⁾)
# (1 thread: 717 ms); whole forward 0.95× at L = 16384, 0.98× at 4096, but 1.05× at 2048 and
# no gain at 1024 (benchmarks/tile_threads_ab.py), hence the threshold. The rounds' tiles on
# threads were tried too and not kept: 1.07× slower at 4096, no gain at 16384.
TILE_THREADS_MIN_ROWS = 3072


class TileThreads:
    """Runs independent row ranges of a no-grad CPU computation on torch's thread count of
    Python threads, each torch op single-threaded, and restores the thread count after.

    ``workers(rows, device)`` says how many ranges to cut (1: run inline). ``run(fn, ranges)``
    calls ``fn(lo, hi, worker)`` for each range, range 0 on the calling thread; ``worker``
    picks per-thread scratch (``scratch``) and tallies. torch.set_num_threads is process-wide,
    so torch work on other threads of the process runs single-threaded for that long.
    Grad and inference mode are thread-local in torch and are carried into the workers."""

    def __init__(self):
        self._pool = None
        self._pid = None  # the process that made the pool: a forked child must make its own

    @staticmethod
    def workers(rows: int, device: torch.device) -> int:
        # TILE_THREADS_MIN_ROWS is read at call time (benchmarks and tests change it).
        if torch.is_grad_enabled() or device.type != "cpu" or rows < TILE_THREADS_MIN_ROWS:
            return 1
        return max(1, min(torch.get_num_threads(), rows // 256))

    def run(self, fn, ranges: list[tuple[int, int]]) -> None:
        if len(ranges) == 1:
            fn(*ranges[0], 0)
            return
        from concurrent.futures import ThreadPoolExecutor

        import os

        if self._pid != os.getpid():  # after a fork the pool's threads do not exist here
            self._pool = None
        if self._pool is None or self._pool._max_workers < len(ranges) - 1:
            if self._pool is not None:
                self._pool.shutdown()
            self._pool = ThreadPoolExecutor(len(ranges) - 1, thread_name_prefix="ehope-ghn-tiles")
            self._pid = os.getpid()
        inference = torch.is_inference_mode_enabled()

        def call(lo, hi, worker):
            with torch.inference_mode(inference), torch.no_grad():
                fn(lo, hi, worker)

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            futures = [self._pool.submit(call, lo, hi, w) for w, (lo, hi) in enumerate(ranges[1:], 1)]
            call(*ranges[0], 0)
            for future in futures:
                future.result()
        finally:
            torch.set_num_threads(threads)

    @staticmethod
    def ranges(rows: int, parts: int, tile: int) -> list[tuple[int, int]]:
        """``parts`` contiguous ranges of whole tiles covering [0, rows)."""
        tiles = -(-rows // tile)
        cuts = [min(rows, (tiles * i // parts) * tile) for i in range(parts + 1)]
        return [(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:]) if hi > lo]

    @staticmethod
    def scratch(ws, worker: int):
        """``ws`` with names of its own for worker > 0 (workers must not share scratch)."""
        if worker == 0:
            return ws
        return lambda name, shape, like: ws(f"{name}@{worker}", shape, like)

    def __getstate__(self):  # a module holding one stays picklable / deep-copyable
        return {"_pool": None, "_pid": None}


class GrassmannRound(nn.Module):
    """One round of Eq. 2–3 with its own A_t (shared by every route that runs round t).

    Bases are stored as rows, ``ut[i] = U_iᵀ`` (k, n), so that the members of a hyperedge
    stacked side by side, W_e = [W_j] ∈ R^{n×|e|k}, are a free view (E, |e|k, n) of
    contiguous memory and every product is one batched matmul without copies.
    """

    def __init__(self, n: int, tile_rows: int = 256):
        super().__init__()
        self.tile_rows = tile_rows
        # Start near the identity: φ(U) ≈ UUᵀ, M_e ≈ the members' mean projector.
        self.A = nn.Parameter(torch.eye(n) + torch.randn(n, n) / (8.0 * math.sqrt(n)))

    @staticmethod
    def hyperedge_messages(ut, wt, m: int, tally: dict[str, int], ws=_none_ws) -> torch.Tensor:
        """η·(M_e U_i)ᵀ for the members of E hyperedges of m members, stored as consecutive
        rows (``Hyperedges.size_sorted``): W_e and U_e are free (E, m·k, n) views. ``wt``
        holds √(η/m)·W_jᵀ, so both forms below return η·Y without any scaling pass. Without
        autograd the result lands in the scratch ``u_bar``, where ``_step`` turns it into Ū
        and then into the retracted basis in place."""
        rows, k, n = ut.shape
        count = rows // m
        w_e = wt.reshape(count, m * k, n)  # √(η/m)·W_eᵀ
        u_e = ut.reshape(count, m * k, n)  # U_eᵀ
        flops, form = message_flops(n, k, m, count)
        y_out = ws("u_bar", (count, m * k, n), ut)
        if form == "factored":
            # ηY_e = (η/m)·W_e (W_eᵀ U_e) via the small (mk × mk) Gram.
            gram = torch.bmm(w_e, u_e.transpose(1, 2), out=ws("mgram", (count, m * k, m * k), ut))
            y_e = torch.bmm(gram.transpose(1, 2), w_e, out=y_out)
        else:
            # ηY_e = U_e (η/m)(W_e W_eᵀ) with the n × n projector mean M_e formed once.
            proj = torch.bmm(w_e.transpose(1, 2), w_e, out=ws("proj", (count, n, n), ut))
            y_e = torch.bmm(u_e, proj, out=y_out)
        _add(tally, "message", flops)
        return y_e.reshape(rows, k, n)

    @staticmethod
    def pairwise_messages(ut, wt, neighbors: torch.Tensor, tally: dict[str, int]) -> torch.Tensor:
        """Mean over {i} ∪ N(i) of φ(U_j)U_i = W_j(W_jᵀU_i): one message per edge (ablation d).
        ``wt`` holds √η·W_jᵀ, so this returns η·Y."""
        n_agents, k, n = ut.shape
        table = torch.cat([torch.arange(n_agents, device=ut.device).unsqueeze(1), neighbors], dim=1)
        valid = table >= 0
        width = table.shape[1]
        # Padded slots gather an all-zero row (index n_agents), not agent 0 weighted by 0:
        # 0 · NaN is NaN, so a non-finite agent would otherwise reach every padded agent.
        rows = torch.cat([wt.reshape(n_agents, k * n), wt.new_zeros(1, k * n)])
        w_nb = rows.index_select(0, torch.where(valid, table, n_agents).reshape(-1)).reshape(n_agents, width * k, n)
        weight = (valid.to(ut.dtype) / valid.sum(dim=1, keepdim=True).to(ut.dtype)).repeat_interleave(k, dim=1)
        gram = (w_nb @ ut.transpose(1, 2)) * weight.unsqueeze(-1)  # padded slots weigh 0
        _add(tally, "message", 4 * n * width * k * k * n_agents)
        _add(tally, "scale", width * k * k * n_agents)
        return gram.transpose(1, 2) @ w_nb

    @staticmethod
    def _step(ut, yt, retraction: str, tally: dict[str, int], ws=_none_ws,
              degrees: dict[int, int] | None = None) -> torch.Tensor:
        """Eq. 3 and the retraction for rows ``ut`` with messages ``yt`` = η·Y.

        Ū = U + ηΨ with Ψ = (I − UUᵀ)Y is, in rows, Ūᵀ = ηYᵀ + (I − ηYᵀU)Uᵀ: two batched
        matmuls (the k × k factor D and D·Uᵀ + ηYᵀ) and no elementwise pass over the bases.
        Without autograd both Ū and the retracted basis overwrite ``yt`` (a scratch the
        caller owns): no copies in or out of the GEMM and the triangular solve (the polar
        retraction returns its own scratch, ``polar_q``). ``degrees`` collects the polar
        series degrees used ({degree: rows})."""
        rows, k, n = ut.shape
        inplace = not torch.is_grad_enabled()
        eye = torch.eye(k, dtype=ut.dtype, device=ut.device)
        d = torch.baddbmm(eye, yt, ut.transpose(1, 2), alpha=-1.0, out=ws("d", (rows, k, k), ut))  # I − ηYᵀU
        u_bar = torch.baddbmm(yt, d, ut, out=yt if inplace else None)
        _add(tally, "tangent", (4 * n * k * k + k * k) * rows)
        _add(tally, "update", n * k * rows)
        if retraction == "polar":
            q, degree = polar_rows(u_bar, ws=ws)
            _add(tally, "retraction", polar_flops(n, k, degree) * rows)
            if degrees is not None and rows:
                degrees[degree] = degrees.get(degree, 0) + rows
            return q
        if retraction == "cholesky":
            _add(tally, "retraction", cholesky_qr_flops(n, k) * rows)
            return cholesky_qr_rows(u_bar, out=u_bar if inplace else None, gram_out=ws("gram", (rows, k, k), ut))
        _add(tally, "retraction", householder_qr_flops(n, k) * rows)
        return qr_rows(u_bar)

    def _scaled_a(self, scale, tally: dict[str, int]) -> torch.Tensor:
        """(c·A_t)ᵀ for c = √(η/m): φ is quadratic in A_t, so the step size and the 1/|e| of
        the mean ride on the n × n matrix instead of an extra pass over every message."""
        n = self.A.shape[0]
        _add(tally, "scale", n * n)
        return (self.A * scale).t()

    def _phi(self, ut, a_t, tally: dict[str, int], ws=_none_ws) -> torch.Tensor:
        rows, k, n = ut.shape
        _add(tally, "phi", 2 * n * n * k * rows)
        # W_jᵀ = U_jᵀ A_tᵀ: one (rows·k × n) @ (n × n) GEMM on the 2-D view (the 3-D
        # broadcast matmul path is ~2× slower for this shape).
        return torch.mm(ut.reshape(rows * k, n), a_t, out=ws("w", (rows * k, n), ut)).reshape(rows, k, n)

    def forward(self, ut, graph, eta, retraction: str, tally: dict[str, int], perm: torch.Tensor | None = None,
                ws=_none_ws, degrees: dict[int, int] | None = None) -> torch.Tensor:
        """One round on all rows ``ut`` (row i stays agent i). ``graph`` is a neighbour table
        (pairwise) or the [(m, E_m)] blocks of the size-sorted agent order ``perm``
        (hyperedges). Singletons (m = 1) have no neighbour and keep U (Eq. 3 with an empty
        sum): they are not touched at all. Without autograd the new bases overwrite ``ut``
        row by row (each tile gathers its rows before writing them back, and the hyperedges
        partition the rows); with autograd the result is a new tensor. ``ws``
        (``Workspace.get``) supplies scratch when autograd is off."""
        if isinstance(graph, torch.Tensor):
            if ut.shape[0] == 0:
                return ut
            yt = self.pairwise_messages(ut, self._phi(ut, self._scaled_a(eta.sqrt(), tally), tally), graph, tally)
            return self._step(ut, yt, retraction, tally, degrees=degrees)
        rows, k, n = ut.shape
        # Gathers go through the 2-D (rows, k·n) view: index_select copies whole rows there
        # (~7× faster than on the 3-D tensor).
        flat = ut.reshape(rows, k * n)
        if perm is None:
            perm = torch.arange(rows, device=ut.device)
        # Every block is independent: run the whole round block by block. Blocks are cut
        # into tiles of about ``tile_rows`` agents (whole hyperedges) so that a tile's bases
        # stay in cache through all the steps of the round.
        grad = torch.is_grad_enabled()
        rows_done, pieces, row = [], [], 0
        for m, count in graph:
            if m == 1:
                row += count
                continue
            a_t = self._scaled_a((eta / m).sqrt(), tally)
            step = max(1, self.tile_rows // m) * m
            for start in range(row, row + m * count, step):
                stop = min(start + step, row + m * count)
                index = perm[start:stop]
                block = torch.index_select(flat, 0, index, out=ws("block", (stop - start, k * n), ut)).view(-1, k, n)
                yt = self.hyperedge_messages(block, self._phi(block, a_t, tally, ws), m, tally, ws)
                q = self._step(block, yt, retraction, tally, ws=ws, degrees=degrees).reshape(-1, k * n)
                if grad:
                    rows_done.append(index)
                    pieces.append(q)
                else:
                    flat.index_copy_(0, index, q)
            row += m * count
        if pieces:
            flat = flat.index_copy(0, torch.cat(rows_done), torch.cat(pieces))
        return flat.view(rows, k, n)


class _AgentEmbedding(nn.Module):
    """Features (N, C) → raw bases as rows (N, k, n): the first k of k_max shared columns."""

    def __init__(self, dim: int, n: int, max_k: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(max_k, n, dim) / math.sqrt(dim))
        # A random full-rank offset keeps the map full rank even for all-zero features.
        self.bias = nn.Parameter(torch.randn(max_k, n) / math.sqrt(n))

    def forward(self, x: torch.Tensor, k: int, tally: dict[str, int], ws=_none_ws) -> torch.Tensor:
        _, n, dim = self.weight.shape
        z = torch.addmm(self.bias[:k].reshape(k * n), x, self.weight[:k].reshape(k * n, dim).t(),
                        out=ws("z", (x.shape[0], k * n), x))
        _add(tally, "embed", (2 * dim * n * k + n * k) * x.shape[0])
        return z.reshape(-1, k, n)


class _Flattened:
    """The real (unmasked) agents of a (B, L) batch as one list with frame ids; ``order``
    (positions, frames, feature keys → permutation) lists them in another order, gathering
    the features once (the residual still lands on each agent's own slot)."""

    def __init__(self, features, positions, mask, order=None, keep=None):
        b, l, c = features.shape
        self.shape = (b, l, c)
        self.index = mask.reshape(-1).nonzero().squeeze(1)
        self.pos = positions.reshape(b * l, 2)[self.index].to(features.dtype)
        self.frame = torch.div(self.index, l, rounding_mode="floor")
        if not bool(torch.isfinite(self.pos).all()):
            raise ValueError("positions of real (mask=True) agents must be finite metres")
        if order is not None:
            tie = feature_key(features.reshape(b * l, c).index_select(0, self.index))
            perm = order(self.pos, self.frame, tie)
            self.index, self.pos, self.frame = (t.index_select(0, perm) for t in (self.index, self.pos, self.frame))
        self.total = int(self.index.numel())  # real agents, kept or not
        if keep is not None:
            rows = keep(self.pos, self.frame).nonzero().squeeze(1)
            if rows.numel() < self.total:
                self.index, self.pos, self.frame = (t.index_select(0, rows) for t in (self.index, self.pos, self.frame))
        self.x = features.reshape(b * l, c).index_select(0, self.index)

    def scatter_residual(self, features, delta):
        """features + delta on the real agents' slots, padding slots as they were (one pass)."""
        b, l, c = self.shape
        return features.reshape(b * l, c).index_add(0, self.index, delta.to(features.dtype)).reshape(b, l, c)


def init_flops(n: int, k: int, retraction: str) -> int:
    """First orthonormalisation: Householder QR, or one Cholesky-QR pass and one
    Newton–Schulz polish step (``cholesky_qr_polished_rows``; its rare fallback, a second
    Cholesky-QR pass, costs cholesky_qr_flops − polish_flops more and is tallied as run)."""
    return householder_qr_flops(n, k) if retraction == "qr" else cholesky_qr_flops(n, k) + polish_flops(n, k)


class GrassmannHypergraphNet(nn.Module):
    """Eq. 2–3 message passing on Gr(k, R^n) over hyperedges of nearby, similar agents."""

    def __init__(self, config: GHNConfig):
        super().__init__()
        self.config = config
        c = config
        self.embed = _AgentEmbedding(c.dim, c.n, c.max_k)
        self.rounds = nn.ModuleList(GrassmannRound(c.n) for _ in range(c.max_rounds))
        self.log_eta = nn.Parameter(torch.full((len(c.routes), c.max_rounds), math.log(c.eta_init)))
        self.probes = nn.Parameter(torch.randn(c.probes, c.n) / math.sqrt(c.n))
        self.readout = nn.ModuleList(nn.Linear(c.probes, c.dim, bias=False) for _ in c.routes)
        self.last_stats: InteractionStats | None = None
        self.workspace = Workspace()  # inference scratch (not state: never saved or moved)
        self.tile_threads = TileThreads()  # large no-grad CPU forwards: tiles on several threads

    def _probe_energy(self, ut: torch.Tensor, tally: dict[str, int], tile: int = 512, ws=None) -> torch.Tensor:
        """r_p = ‖U_iᵀq_p‖²: how much of probe p lies in the agent's subspace. One GEMM per
        tile on the 2-D (tile·k, n) view; the (tile, k, P) projections stay in cache instead
        of an (N, k, P) tensor."""
        ws = self.workspace.get if ws is None else ws
        p, n = self.probes.shape
        rows, k = ut.shape[0], ut.shape[1]
        _add(tally, "readout", (2 * p * n * k + 2 * p * k) * rows)
        probes_t = self.probes.t()
        out = []
        for chunk in ut.split(tile):
            proj = torch.mm(chunk.reshape(-1, n), probes_t, out=ws("probe", (chunk.shape[0] * k, p), ut))
            # square().sum(1), not vector_norm(dim=1): the latter's strided reduction is ~10× slower.
            proj = proj.square() if torch.is_grad_enabled() else proj.square_()
            out.append(proj.reshape(-1, k, p).sum(dim=1))
        return torch.cat(out) if len(out) > 1 else (out[0] if out else ut.new_zeros(0, p))

    def forward(self, features: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor, route: int) -> torch.Tensor:
        c = self.config
        check_inputs(features, positions, mask, route, len(c.routes))
        if features.shape[-1] != c.dim:
            raise ValueError(f"features have width {features.shape[-1]}, the GHN was built for dim={c.dim}")
        rounds, k = c.routes[route]
        side = c.eps_s / math.sqrt(2.0)
        # Canonical hyperedge-grid order (``spatial_order``): the output does not depend on
        # the order of the agents, ties included, and a hyperedge's members, and neighbouring
        # cells, are in nearby rows.
        order = lambda pos, frame, tie: spatial_order(pos, frame, c.eps_s, tie)  # noqa: E731
        keep = None
        if c.edges == "hyper":
            # Agents alone in their cell on every grid of this route are singletons in every
            # round (Eq. 3 with an empty sum): U stays U⁰, the read-out difference is 0 and the
            # output is the input. They are left out before the embedding. With h_max = 1 every
            # hyperedge is a singleton, so nobody is kept.
            offsets = {0.5 * side if (c.shift_grid and t % 2 == 1) else 0.0 for t in range(rounds)}
            if c.h_max == 1:
                keep = lambda pos, frame: torch.zeros(pos.shape[0], dtype=torch.bool, device=pos.device)  # noqa: E731
            else:
                keep = lambda pos, frame: shares_a_cell(pos, frame, c.eps_s, offsets)  # noqa: E731
        agents = _Flattened(features, positions, mask, order=order, keep=keep)
        n_agents = agents.x.shape[0]
        tally: dict[str, int] = {}
        stats = InteractionStats(route=route, agents=agents.total, isolated=agents.total - n_agents)
        if n_agents == 0:
            stats.sizes = [{1: agents.total} for _ in range(rounds)] if agents.total and c.edges == "hyper" else []
            stats.flops = _finish(tally)
            self.last_stats = stats
            return features
        ut, r0 = self._initial_bases(agents.x, k, tally)
        retraction = stats.retraction = resolve_retraction(c.retraction, agents.total, k, features.device)
        eta = self.log_eta[route].exp()
        # Eq. 3 with no hyperedge containing i leaves U_i as it is: agents without a
        # neighbour (singleton groups) skip the round, so the cost follows the interactions.
        neighbors = None
        if c.edges == "pairwise":
            neighbors = radius_neighbors(agents.pos, agents.frame, c.eps_s, c.h_max - 1)
            current = ((neighbors >= 0).sum(dim=1) > 0).nonzero().squeeze(1)
            remap = torch.full((n_agents,), -1, dtype=torch.long, device=features.device)
            remap[current] = torch.arange(current.numel(), device=features.device)
            # Neighbours of an agent with neighbours have one too (the radius is symmetric).
            neighbors = torch.where(neighbors >= 0, remap[neighbors.clamp_min(0)], -1)[current]
            # Compute only as many neighbour slots as the densest agent needs.
            neighbors = neighbors[:, : int((neighbors >= 0).sum(dim=1).max()) if current.numel() else 0]
            ut = ut.index_select(0, current)
        for t in range(rounds):
            if neighbors is not None:
                graph = neighbors
                sizes = {1: n_agents - int(current.numel())}  # isolated agents
                if current.numel():
                    sizes[int(neighbors.shape[1]) + 1] = int(current.numel())  # computed slots incl. self
                stats.sizes.append(sizes)
                ut = self.rounds[t](ut, graph, eta[t], retraction, tally, degrees=stats.polar_degrees)
                continue
            offset = 0.5 * side if (c.shift_grid and t % 2 == 1) else 0.0
            with torch.no_grad():
                edges = build_hyperedges(agents.pos, agents.frame, c.eps_s, c.h_max,
                                         offset=offset, bases=ut.detach(),
                                         min_overlap=c.overlap_ratio * k / c.n, passes=c.grassmann_passes,
                                         workspace=self.workspace.get)
            _add(tally, "group", (2 * c.n * k * k + 2 * k * k) * edges.checked)
            sizes = edges.size_histogram()
            if stats.isolated:
                sizes[1] = sizes.get(1, 0) + stats.isolated
            stats.sizes.append(sizes)
            perm, buckets = edges.size_sorted()
            # Row i of ``ut`` stays agent i: the round updates the rows of its hyperedges.
            ut = self.rounds[t](ut, buckets, eta[t], retraction, tally, perm=perm, ws=self.workspace.get,
                                degrees=stats.polar_degrees)
        r_final = self._probe_energy(ut, tally)
        if neighbors is not None:
            r_final = r0.index_copy(0, current, r_final)
        # × n/k: probe energies of a k-subspace are ≈ k/n of the probe's norm; rescaling
        # gives every route an O(1) read-out at initialisation.
        delta = self.readout[route]((r_final - r0) * (c.n / k))
        _add(tally, "readout", (2 * c.probes + 2 * c.probes * c.dim + c.dim) * n_agents)
        stats.flops = _finish(tally)
        self.last_stats = stats
        return agents.scatter_residual(features, delta)

    def _initial_bases(self, x: torch.Tensor, k: int, tally: dict[str, int], tile: int = 256):
        """Embedding, first orthonormalisation and the starting probe energies r(U^{(0)}),
        a tile of agents at a time: the tile's raw map, its bases and the Gram matrices stay
        in cache from the GEMM to the probes, and only the bases travel to memory. Returns
        (bases as rows (N, k, n), r0 (N, P)); without autograd the bases are the workspace's
        ``bases`` buffer, which the rounds then update in place."""
        c, ws = self.config, self.workspace.get
        rows = x.shape[0]
        if c.retraction == "qr":
            ut = qr_rows(self.embed(x, k, tally))
            _add(tally, "qr_init", init_flops(c.n, k, c.retraction) * rows)
            return ut, self._probe_energy(ut, tally)
        out = ws("bases", (rows, k, c.n), x)
        workers = 1 if out is None else self.tile_threads.workers(rows, x.device)
        ranges = self.tile_threads.ranges(rows, workers, tile)
        tallies = [{} for _ in ranges]
        bases, energies = [[] for _ in ranges], [[] for _ in ranges]

        def tiles(lo: int, hi: int, worker: int) -> None:
            wws, wtally = TileThreads.scratch(ws, worker), tallies[worker]
            for start in range(lo, hi, tile):
                stop = min(start + tile, hi)
                z = self.embed(x[start:stop], k, wtally, wws)
                # One Cholesky-QR pass and a Newton–Schulz step; CholeskyQR2 for a tile too far
                # from orthonormal after the first pass.
                q, polished = cholesky_qr_polished_rows(z, ws=wws, out=None if out is None else out[start:stop],
                                                        overwrite_input=out is not None)
                second = polish_flops(c.n, k) if polished else cholesky_qr_flops(c.n, k)
                _add(wtally, "qr_init", (cholesky_qr_flops(c.n, k) + second) * (stop - start))
                energies[worker].append(self._probe_energy(q, wtally, ws=wws))
                bases[worker].append(q)

        self.tile_threads.run(tiles, ranges)
        for part in tallies:
            for key, value in part.items():
                _add(tally, key, value)
        bases, energies = [b for part in bases for b in part], [e for part in energies for e in part]
        ut = out if out is not None else torch.cat(bases)
        return ut, torch.cat(energies) if len(energies) > 1 else energies[0]

    def flops(self, num_agents: int, route: int, members: int | None = None,
              polar_degree: int = POLAR_NOMINAL_DEGREE, threads: int | None = None,
              cells: int | None = None) -> dict[str, int]:
        """Analytic FLOPs of one forward on ``num_agents`` real agents.

        Assumes every hyperedge has ``members`` members (default ``h_max``, the worst case
        for the messages under bounded density; one last hyperedge takes the remainder),
        that the agents occupy ``cells`` grid cells on every round's grid (default: one cell
        per hyperedge) and that every non-anchor passes the Grassmann test at its cell's
        first anchor, so each round tests L − cells agents (a cell of more than h_max agents
        holds several hyperedges but one anchor; agents failing the test would be tested
        again, up to ``grassmann_passes`` times). With h_max = 1 nothing can interact and the
        count is 0, as the forward skips every agent. For the pairwise variant, every agent
        has h_max − 1 neighbours. Matmuls count 2 FLOPs per multiply-add; QR, Cholesky and
        the triangular solve use the textbook counts in layers/grassmann.py; elementwise ops
        1 per element; index/gather/sort ops move data and count 0. The polar retraction's
        series degree depends on the data (on ‖ŪᵀŪ − I‖_F); the count assumes
        ``polar_degree`` (default 6, enough for ‖ŪᵀŪ − I‖_F ≤ 0.17: the shipped detector's
        99th percentile is 0.15, its largest 0.19 needs 7); ``last_stats`` has the degrees run.
        "auto" resolves as a CPU forward on ``num_agents`` agents with ``threads`` threads
        would (default: torch's current count), so it can count a polar retraction.
        """
        c = self.config
        if isinstance(route, bool) or not isinstance(route, int) or not 0 <= route < len(c.routes):
            raise ConfigError(f"route must be an int in [0, {len(c.routes)}), got {route!r}")
        rounds, k = c.routes[route]
        n, big_n = c.n, int(num_agents)
        m = c.h_max if members is None else int(members)
        if m < 1:
            raise ConfigError(f"members must be ≥ 1, got {m}")
        tally: dict[str, int] = {}
        if big_n == 0 or (c.edges == "hyper" and c.h_max == 1):
            return _finish(tally)
        _add(tally, "embed", (2 * c.dim * n * k + n * k) * big_n)
        _add(tally, "qr_init", init_flops(n, k, c.retraction) * big_n)
        full, rest = divmod(big_n, m)
        hist = {m: full} if full else {}
        if rest:
            hist[rest] = hist.get(rest, 0) + 1
        edges = sum(hist.values())
        if cells is not None and not 1 <= int(cells) <= big_n:
            raise ConfigError(f"cells must be in [1, num_agents={big_n}], got {cells!r}")
        anchors = edges if cells is None else int(cells)
        # Singletons (members = 1) have no neighbour and skip the rounds (Ū = U).
        active = big_n - hist.get(1, 0) if c.edges == "hyper" else (big_n if c.h_max > 1 else 0)
        retraction = {"polar": polar_flops(n, k, polar_degree), "cholesky": cholesky_qr_flops(n, k),
                      "qr": householder_qr_flops(n, k)}[resolve_retraction(c.retraction, big_n, k, threads=threads)]
        for _ in range(rounds):
            if c.edges == "hyper":
                _add(tally, "group", (2 * n * k * k + 2 * k * k) * (big_n - anchors))
                for size, count in hist.items():
                    if size > 1:
                        _add(tally, "message", message_flops(n, k, size, count)[0])
                        _add(tally, "scale", n * n)  # √(η/m)·A_t, once per hyperedge size
            elif active:
                _add(tally, "message", 4 * n * c.h_max * k * k * active)
                _add(tally, "scale", c.h_max * k * k * active + n * n)
            if active:
                _add(tally, "phi", 2 * n * n * k * active)
                _add(tally, "tangent", (4 * n * k * k + k * k) * active)
                _add(tally, "update", n * k * active)
                _add(tally, "retraction", retraction * active)
        final_probes = big_n if c.edges == "hyper" else active
        _add(tally, "readout", ((2 * c.probes * n * k + 2 * c.probes * k) * (big_n + final_probes)
                                + (2 * c.probes + 2 * c.probes * c.dim + c.dim) * big_n))
        return _finish(tally)


class EuclideanHypergraphNet(nn.Module):
    """Ablation (c), "w/o Grassmann": the same hyperedges and rounds, but agent i carries an
    unconstrained X_i ∈ R^{n×k} (a vector of n·k numbers) instead of a subspace.

        M_e = (1/|e|) Σ_{j∈e} A_t X_j,   X_i ← norm(X_i + η_t (M_e − X_i))

    ``norm`` rescales X_i to unit RMS (the Euclidean stand-in for the retraction). Hyperedges
    are spatial only (there is no Grassmann distance between vectors to test). The read-out
    is a per-route linear map of vec(X^{(ℓ)} − X^{(0)}).
    """

    def __init__(self, config: GHNConfig):
        super().__init__()
        self.config = config
        c = config
        self.embed = _AgentEmbedding(c.dim, c.n, c.max_k)
        self.A = nn.ParameterList(nn.Parameter(torch.eye(c.n) + torch.randn(c.n, c.n) / (8.0 * math.sqrt(c.n)))
                                  for _ in range(c.max_rounds))
        self.log_eta = nn.Parameter(torch.full((len(c.routes), c.max_rounds), math.log(c.eta_init)))
        self.readout = nn.ModuleList(nn.Linear(c.n * k, c.dim, bias=False) for _, k in c.routes)
        self.last_stats: InteractionStats | None = None

    @staticmethod
    def _normalise(x: torch.Tensor, tally: dict[str, int]) -> torch.Tensor:
        _add(tally, "norm", 4 * x[0].numel() * x.shape[0])
        return x * torch.rsqrt(x.square().mean(dim=(1, 2), keepdim=True) + 1e-6)

    def forward(self, features: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor, route: int) -> torch.Tensor:
        c = self.config
        check_inputs(features, positions, mask, route, len(c.routes))
        if features.shape[-1] != c.dim:
            raise ValueError(f"features have width {features.shape[-1]}, the network was built for dim={c.dim}")
        rounds, k = c.routes[route]
        # The canonical order of the GHN: ties in the grid are broken the same way whatever
        # the order of the agents, so the output is permutation-equivariant.
        agents = _Flattened(features, positions, mask,
                            order=lambda pos, frame, tie: spatial_order(pos, frame, c.eps_s, tie))
        n_agents, n = agents.x.shape[0], c.n
        tally: dict[str, int] = {}
        stats = InteractionStats(route=route, agents=n_agents)
        if n_agents == 0:
            self.last_stats = stats
            return features
        x = self._normalise(self.embed(agents.x, k, tally), tally)
        x0 = x
        side = c.eps_s / math.sqrt(2.0)
        eta = self.log_eta[route].exp()
        for t in range(rounds):
            offset = 0.5 * side if (c.shift_grid and t % 2 == 1) else 0.0
            with torch.no_grad():
                edges = build_hyperedges(agents.pos, agents.frame, c.eps_s, c.h_max, offset=offset)
            stats.sizes.append(edges.size_histogram())
            w = x @ self.A[t].t()  # rows: (A_t X_j)ᵀ
            _add(tally, "phi", 2 * n * n * k * n_agents)
            mean = torch.zeros(edges.num_edges, k, n, dtype=x.dtype, device=x.device).index_add(0, edges.edge_of, w)
            mean = mean / edges.sizes.to(x.dtype)[:, None, None]
            _add(tally, "mean", n * k * (n_agents + edges.num_edges))
            x = self._normalise(x + eta[t] * (mean[edges.edge_of] - x), tally)
            _add(tally, "update", 3 * n * k * n_agents)
        delta = self.readout[route]((x - x0).reshape(n_agents, n * k))
        _add(tally, "readout", (n * k + 2 * n * k * c.dim + c.dim) * n_agents)
        stats.flops = _finish(tally)
        self.last_stats = stats
        return agents.scatter_residual(features, delta)

    def flops(self, num_agents: int, route: int, members: int | None = None) -> dict[str, int]:
        """Analytic FLOPs (all hyperedges with ``members`` members, default h_max)."""
        c = self.config
        if not 0 <= route < len(c.routes):
            raise ConfigError(f"route must be in [0, {len(c.routes)}), got {route!r}")
        rounds, k = c.routes[route]
        n, big_n = c.n, int(num_agents)
        m = c.h_max if members is None else int(members)
        edges = -(-big_n // m)
        tally: dict[str, int] = {}
        if big_n == 0:
            return _finish(tally)
        _add(tally, "embed", (2 * c.dim * n * k + n * k) * big_n)
        _add(tally, "norm", 4 * n * k * big_n * (rounds + 1))
        for _ in range(rounds):
            _add(tally, "phi", 2 * n * n * k * big_n)
            _add(tally, "mean", n * k * (big_n + edges))
            _add(tally, "update", 3 * n * k * big_n)
        _add(tally, "readout", (n * k + 2 * n * k * c.dim + c.dim) * big_n)
        return _finish(tally)
