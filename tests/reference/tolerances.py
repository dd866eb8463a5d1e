"""How each frozen output is compared, and why that tolerance.

Two tiers. **Portable** (:func:`mismatch`, every machine): exact where the computation is
elementwise IEEE-754 arithmetic that every x86 vector width rounds alike, and a stated float32
bound where it is not (a network's reductions, whose order differs between kernels, and
``torch.randn``, whose normal transform differs in the last bits between CPU kernels).
**Bitwise** (the test ``test_outputs_are_bitwise_identical_on_the_reference_platform``): every
output exactly, on the platform that made the references (same torch, CPU capability and CPU
model, one thread), which is what a behaviour-preserving refactor must keep.

The bounds were measured on the platform of the references (AMD EPYC, AVX2) by forcing other
kernel paths, ``ATEN_CPU_CAPABILITY=default`` (ATen's non-vectorised kernels and the other normal
transform of ``torch.randn``), ``ONEDNN_MAX_CPU_ISA=SSE41`` (convolutions),
``MKL_ENABLE_INSTRUCTIONS=SSE4_2`` (matrix products), all three together, and two threads
instead of one: an AVX-512 CPU's kernels are further code paths of the same kinds (other
vector widths and accumulation orders, possibly another normal transform), and each bound
below is 10-20x the largest difference seen (the linear beta schedule's, a count of ulps,
follows from its formula).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

ACTION_ATOL = 2e-5
"""Actions (m for positions, unit quaternion components): the spread measured across kernel
paths was at most 1.0e-6 (weights and sampling noise differing in their last bits included), so
2e-5 is 20x that; a single weight of the tactile encoder's first convolution changed by 1e-3
moves an action by 4e-5 and fails (``test_a_changed_weight_or_input_fails_the_comparison``)."""
NOISY_SAMPLE_ATOL = 2e-5
"""x_{t-1} of the samplers that draw noise (DDPM, DDIM with eta = 1): the generator's normal
values differ by up to ~4 float32 ulps between kernels (1.07e-6 at |z| <= 3.3 seen); through
100 steps whose coefficients are at most 1 the difference stayed <= 1.7e-6 (12x margin)."""
NOISE_ATOL = 2e-5
"""The first sampling noise of ``predict_action``'s generator: 1.07e-6 seen (4 ulps at 3.3)."""
LINEAR_BETAS_RTOL = 2.0 ** -22
"""The linear beta schedule is ``torch.linspace``, whose vectorised formula differs from the
scalar one by one float32 ulp (9.3e-10 at 0.02 seen): 2 ulps relative."""
LINEAR_ALPHAS_CUMPROD_RTOL = 1e-6
"""Its cumulative product: 100 factors 1 - beta, each off by <= 4e-9, move the product by
<= 4e-7 relative."""
WEIGHT_SUM_RTOL = 1e-6
"""The weights' float64 sums (:func:`tests.reference.cases.weight_sums`): seeded weights differ
between the normal transforms in their last bits only (relative 1e-7); another draw, order of
initialisation or initialiser moves a sum by far more."""


@dataclass(frozen=True)
class Tolerance:
    """``|got - want| <= atol + rtol * |want|`` (both 0: bitwise equal); ``why`` says why."""

    atol: float = 0.0
    rtol: float = 0.0
    why: str = "elementwise IEEE-754 arithmetic: the same bits on every CPU"


EXACT_INTEGER = Tolerance(why="an integer image from elementwise float64 arithmetic and floor")
EXACT_NORMALIZER = Tolerance(why="min, max and elementwise float64 arithmetic, rounded once to float32")
EXACT_SCHEDULE = Tolerance(why="Python float64 arithmetic rounded once to float32, a sequential cumprod")
EXACT_ELEMENTWISE = Tolerance()


def tolerance(file: str, name: str) -> Tolerance:
    """The portable tolerance of output ``name`` of reference file ``file`` (a key of
    :data:`tests.reference.cases.OUTPUT_FILES`)."""
    if file == "tactile":
        return EXACT_INTEGER
    if file == "normalizer":
        return EXACT_NORMALIZER
    if file == "schedulers":
        if name == "linear/betas":
            return Tolerance(rtol=LINEAR_BETAS_RTOL, why="torch.linspace: one ulp between kernels")
        if name == "linear/alphas_cumprod":
            return Tolerance(rtol=LINEAR_ALPHAS_CUMPROD_RTOL, why="the cumprod of those betas")
        if name.startswith("squaredcos_cap_v2/"):
            return EXACT_SCHEDULE
        if name.startswith(("ddpm", "ddim_eta1/")) and not name.endswith("/timesteps"):
            return Tolerance(atol=NOISY_SAMPLE_ATOL, why="generator noise differs in the last bits "
                             "between CPU kernels (x0 scaled by 1/sqrt(alpha_bar_t), see mismatch)")
        return EXACT_ELEMENTWISE
    if file == "policy":
        if name == "noise":
            return Tolerance(atol=NOISE_ATOL, why="torch.randn's normal transform differs per kernel")
        return Tolerance(atol=ACTION_ATOL, why="float32 network reductions in kernel-specific order "
                         "(the gripper, thresholded with a margin, is compared exactly)")
    raise KeyError(f"no tolerance for reference file {file!r}")


def mismatch(file: str, name: str, got: torch.Tensor, want: torch.Tensor,
             reference: dict[str, torch.Tensor] | None = None) -> str | None:
    """Why ``got`` does not match the frozen ``want`` within the portable tolerance of
    ``file``/``name``, or None. ``reference``: the whole frozen file (a noisy sampler's ``x0`` is
    compared with ``NOISY_SAMPLE_ATOL / sqrt(alpha_bar_t)`` per step, from its ``timesteps`` and
    the frozen ``squaredcos_cap_v2/alphas_cumprod``: x0 = (x_t - sqrt(1 - alpha_bar) eps) /
    sqrt(alpha_bar) scales the difference of x_t by that factor)."""
    where = f"{file}/{name}"
    if tuple(got.shape) != tuple(want.shape) or got.dtype != want.dtype:
        return f"{where}: got {tuple(got.shape)} {got.dtype}, reference {tuple(want.shape)} {want.dtype}"
    tol = tolerance(file, name)
    if tol.atol == 0.0 and tol.rtol == 0.0:
        if torch.equal(got, want):
            return None
        diff = got != want
        return (f"{where}: {int(diff.sum())} of {got.numel()} values differ ({tol.why}: exact), "
                f"first at {tuple(int(i) for i in diff.nonzero()[0])}")
    g, w = got.double(), want.double()
    bound = tol.atol + tol.rtol * w.abs()
    if file == "schedulers" and name.endswith("/x0") and reference is not None:
        prefix = name.rsplit("/", 1)[0]
        acp = reference["squaredcos_cap_v2/alphas_cumprod"].double()
        t = reference[f"{prefix}/timesteps"]
        bound = bound / acp[t].sqrt().reshape(-1, *([1] * (g.dim() - 1)))
    if file == "policy" and name.startswith("action/"):
        if not torch.equal(got[..., -1], want[..., -1]):
            return f"{where}: a gripper command differs (0/1, compared exactly)"
    err = (g - w).abs() - bound
    if bool((err <= 0).all()):
        return None
    worst = int(err.argmax())
    return (f"{where}: |got - reference| up to {float((g - w).abs().flatten()[worst]):.3g} where "
            f"{float(torch.as_tensor(bound).expand_as(g).flatten()[worst]):.3g} is allowed ({tol.why})")


def bitwise_mismatch(where: str, got: torch.Tensor, want: torch.Tensor) -> str | None:
    """Why ``got`` is not bitwise ``want`` (the reference platform's tier), or None."""
    if tuple(got.shape) == tuple(want.shape) and got.dtype == want.dtype and torch.equal(got, want):
        return None
    if tuple(got.shape) != tuple(want.shape) or got.dtype != want.dtype:
        return f"{where}: got {tuple(got.shape)} {got.dtype}, reference {tuple(want.shape)} {want.dtype}"
    d = (got.double() - want.double()).abs().max()
    return f"{where}: not bitwise equal (max |difference| {float(d):.3g})"


def weight_sums_mismatch(case: str, got: dict[str, list[float]], want: dict[str, list[float]]) -> str | None:
    """Why the weights' float64 sums differ from the frozen ones beyond :data:`WEIGHT_SUM_RTOL`
    (a missing, extra or reshaped state entry included), or None."""
    if set(got) != set(want):
        return (f"policy {case}: state entries differ: missing {sorted(set(want) - set(got))[:5]}, "
                f"new {sorted(set(got) - set(want))[:5]}")
    for name in sorted(want):
        (s, a), (ws, wa) = got[name], want[name]
        if not (math.isclose(a, wa, rel_tol=WEIGHT_SUM_RTOL, abs_tol=1e-12)
                and abs(s - ws) <= WEIGHT_SUM_RTOL * max(wa, 1e-12)):
            return (f"policy {case}: weights {name!r} differ (sum {s:.9g} vs {ws:.9g}, "
                    f"|sum| {a:.9g} vs {wa:.9g})")
    return None
