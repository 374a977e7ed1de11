"""The single-link offline study's closed loop compiled with numba: the same bits, 20× faster.

Why compiled code. The study runs 12 trials × 31,000 control periods as lanes of one numpy bank
(`closed_loop.simulate`). At 12 lanes the bank's cost is numpy's per-call overhead, not arithmetic:
a period is about 50 ufunc calls in the controller (core.step 38 µs) and 4 substeps × 13 in the
plant (34 µs), some 90 µs in all, 2.9 s for the study. Fewer calls cannot reach the target of
issue 12 (< 1 s): core.step alone is 1.2 s of it, and the loop is sequential in time, so each
period needs its calls. Nor do processes: splitting the lanes 2 × 6 over the 2 cores leaves the
calls per period as they were (per-call cost): 6 lanes take 2.5 s of CPU against 2.8 s for 12,
and with the workers' start and the traces' return the study took longer split than not. This
module runs the whole loop, plant and controller, inside compiled code: about 4 µs per period
of 12 lanes, 0.12 s for the study (benchmarks/offline_study.py). It is one numba function per
stage of a period (`_compiled_kernels`: measure, filter_velocity, features, law, adapt, hold),
each taking its operands as records by field name (this module's NamedTuples and the plant's
LaneParameters), not one function of 55 positional parameters. What that structure costs,
measured in CPU seconds on the loaded development machine (best of 7): the study 0.136 s as one
function, 0.168 s in stages with the plant's shared one-lane pieces; compiling into an empty
cache, in a new process, 4.1 s of CPU as one function against about 9 s in stages (once per
install or edit; loading from the cache about 1 s either way, Python's start and imports included).

Two forms of the loop, no more. The numpy code is the definition (ControllerCore.step with
RBFEstimator, SimulatedJoint.measure and step, FilteredDifference), and this module is its one
compiled form (`_compiled_kernels`). The plant node's single lane runs the plant's one-lane form
`sim_plant.joint.hold_one_lane` in Python floats, and the compiled loop's plant stage is that very
function compiled, so it is not a copy. The controller node's single link had a third copy of
the law and the estimator in Python floats (ControllerCore._step_one_link, RBFEstimator.
features_of_one_joint and adapt_one_joint); it was removed (issue 20), since it saves little:
core.step on one link, in-process, p50 of 20,000 steps (development machine, loaded): 19 µs with
it, 33 µs without, so 14 µs per step, 0.7 % of a core at 500 Hz. The plant's one-lane form was
kept because it is shared and saves much: 7 µs per step (6 µs before it was cut into the
pieces the compiled loop calls) against 66 µs for the vectorised step at one lane (52 numpy
calls per period).

Bit for bit. Every lane is computed with the operations of the numpy path, in its order, on the
same operands (the plant's `lane_parameters`, the controller's prepared arrays), so each element
gets the same IEEE result and the traces equal the numpy bank's, bit for bit
(test/test_offline_compiled.py), and with them the node runs (which the lock-step tests hold
equal to the numpy bank). Measured on the development machine (AMD EPYC, AVX2 without AVX-512,
glibc, numpy 2.5, numba 0.68) over 4 million inputs each in the study's ranges:

- sin, exp, sqrt and abs compiled (libm's) give numpy's bits: here numpy's float64 sin and
  exp are libm's (where they are not, `available()` says so and the numpy bank runs).
- tanh does not: numpy's own SIMD tanh differs from libm's in the last bit for a quarter to a
  half of the friction arguments (|q'/v_s| < 5).
- np.vecdot (d^ = w·φ and the norms of the projection) is OpenBLAS's ddot: for rows of fewer
  than 16 neurons the plain sequential sum, from 16 on a blocked sum in another order (and
  another machine's OpenBLAS kernel may differ again).

So the loop calls numpy's own float64 loops for these two, the C functions np.tanh and np.vecdot
dispatch to: tanh on the lane vector of each substep, vecdot on the (lanes, neurons) arrays,
which gives numpy's bits by construction, for any number of neurons. They are found through
numpy's documented low-level access to its loops (`ufunc._resolve_dtypes_and_context` and
`ufunc._get_strided_loop`, numpy >= 1.24, meant for JIT compilers: a named capsule holding the
loop, its context and auxdata; `numpy_float64_loop`), not by reading numpy's structs: a numpy
that does not offer it raises, the capsule's name is checked before it is read (a wrong object
raises ValueError, test_offline_compiled), and `available()` then says why and the numpy bank
runs. The compiled code calls them by symbol name, registered with LLVM at load, so a function
loaded from numba's cache links to this process's loops. Without them the compiled loop could
not be used at all (its bits would differ: the numpy bank would run, 2.9 s); they cost little
against libm's tanh and plain sequential sums (the study compiled: 0.105 s of CPU with numpy's
loops against 0.093 s, best of 5, whose traces differ from numpy's in the last bits).

`available()` says whether the loop can run here: numba importable, no SVML substitution,
numpy's loops available and equal to np.tanh and np.vecdot, the compiled sin, exp, sqrt and rint
equal to numpy's, on samples; `closed_loop.simulate` falls back to the numpy bank otherwise, and for
banks this loop does not cover (`supports`). A change to the law's
arithmetic in the core must be mirrored in `_compiled_kernels`: test_offline_compiled fails
until it is. The plant is not mirrored: its one-lane form, `sim_plant.joint.hold_one_lane`, which
the plant node runs, is compiled as it is, lane after lane.

Costs per process (development machine, 2 shared cores): importing numba 0.3 s; the loop ready
in 0.2 s from numba's cache (`cache=True`: __pycache__ beside the module, or the user's cache
directory, ~/.cache/numba, when the install is read-only as under colcon's install/), about 3 s
compiling into an empty cache (the first run after an install or an edit; with no writable cache
at all, every run, into a temporary directory). Memory (max RSS): numba's import takes a process
from 25 to 93 MB; after the full study 267 MB compiled against 161 MB in numpy.
"""

from __future__ import annotations

import atexit
import ctypes
import math
import shutil
import tempfile
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from rbf_controller.core.model import GravityLinks

KERNEL_CODES = {"none": 0, "gaussian": 1, "laplacian": 2, "imq": 3}


# The records the compiled stages take (`_compiled_kernels`; the plant's is sim_plant.joint.
# LaneParameters). Arrays of shape (lanes,) unless said otherwise, float64; n = neurons.

class ControllerOperands(NamedTuple):
    """The controller's operands as ControllerCore.step and RBFEstimator compute with them: Λ
    [1/s], 1/s_scale [s/rad], the centres (lanes, n), 1/σ, the active neurons as 1.0/0.0 (lanes,
    n), the kernel codes (KERNEL_CODES, int64), G/M [rad/s²], M [kg·m²], k_pwm [N·m], -PWM_max and
    PWM_max [-], the bound of |s| [rad/s], dt·η, (μ(1 - 1e-9))², μ(1 - 1e-12), whether any
    row is padded, and the limit guard's positions low and high [rad]."""

    lam: np.ndarray
    inverse_s_scale: np.ndarray
    centres: np.ndarray
    inverse_width: np.ndarray
    active: np.ndarray
    kernel_code: np.ndarray
    gravity_acceleration_peak: np.ndarray
    inertia: np.ndarray
    torque_per_pwm: np.ndarray
    lowest_pwm: np.ndarray
    highest_pwm: np.ndarray
    s_bound: np.ndarray
    dt_eta: np.ndarray
    boundary_sq: np.ndarray
    ball_radius: np.ndarray
    padded: bool
    guard_low: np.ndarray
    guard_high: np.ndarray


class MeasurementNoise(NamedTuple):
    """SimulatedJoint.measurement_noise: the increments (samples, lanes) [rad], [rad/s] and the
    lanes that have each noise (bool)."""

    position: np.ndarray
    position_noisy: np.ndarray
    velocity: np.ndarray
    velocity_noisy: np.ndarray


class VelocityFilter(NamedTuple):
    """core.velocity.FilteredDifference's operands: whether it runs, dt [s], its time constant [s]."""

    on: bool
    dt: float
    time_constant: float


class Reference(NamedTuple):
    """The reference position [rad], velocity [rad/s], acceleration [rad/s²], (samples, lanes) each."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class LoopState(NamedTuple):
    """What the loop carries from one period to the next, updated in place: the plant's position
    [rad] and velocity [rad/s], the weights (lanes, n), the velocity filter's last position and
    estimate."""

    position: np.ndarray
    velocity: np.ndarray
    weights: np.ndarray
    last_position: np.ndarray
    filter_velocity: np.ndarray


class Log(NamedTuple):
    """What the loop records, (lanes, samples) each: the measurement and the ControlStep fields."""

    position: np.ndarray
    velocity: np.ndarray
    error: np.ndarray
    error_rate: np.ndarray
    combined_error: np.ndarray
    disturbance_estimate: np.ndarray
    weight_norm: np.ndarray
    torque: np.ndarray
    pwm: np.ndarray
    limit_guard: np.ndarray

_state: dict = {}


# numpy's low-level access to its ufunc loops (`ufunc._resolve_dtypes_and_context` and
# `ufunc._get_strided_loop`, documented in their docstrings since numpy 1.24 for JIT compilers):
# a capsule of this name holding a `ufunc_call_info` struct.
_CALL_INFO_CAPSULE = b"numpy_1.24_ufunc_call_info"


class _CallInfo(ctypes.Structure):
    """numpy's ufunc_call_info as `ufunc._get_strided_loop`'s docstring gives it (its first three
    fields: the loop and the two pointers it is called with)."""

    _fields_ = [("strided_loop", ctypes.c_void_p), ("context", ctypes.c_void_p), ("auxdata", ctypes.c_void_p)]


def _capsule_pointer(capsule, name: bytes) -> int:
    """The pointer a PyCapsule holds; ValueError (not a crash) when `capsule` is not a capsule of
    that name, as PyCapsule_GetPointer raises."""
    get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
    get_pointer.restype, get_pointer.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    return get_pointer(capsule, name)


def numpy_float64_loop(ufunc: np.ufunc, fixed_strides: tuple[int, ...] | None = None) -> tuple[object, int, int, int]:
    """numpy's own all-float64 loop of `ufunc`, the one np.<ufunc> runs on float64 arrays, through
    numpy's documented low-level access: (the capsule, which owns the loop's data and must be kept
    alive while the loop is used; the address of the loop, int loop(context, char *const *data,
    npy_intp const *dimensions, npy_intp const *strides, auxdata), 0 on success; its context;
    its auxdata). `fixed_strides` [bytes]: the strides every call will use (numpy may pick a
    loop specialised for them). Raises (AttributeError, TypeError, ValueError) where this numpy
    does not offer that access as documented; the capsule's name is checked before it is read."""
    double = np.dtype(np.float64)
    _, capsule = ufunc._resolve_dtypes_and_context((double,) * (ufunc.nin + ufunc.nout))
    ufunc._get_strided_loop(capsule, fixed_strides=fixed_strides)
    info = _CallInfo.from_address(_capsule_pointer(capsule, _CALL_INFO_CAPSULE))
    if not info.strided_loop:
        raise ValueError(f"numpy gave no float64 loop for {ufunc.__name__}")
    return capsule, info.strided_loop, info.context or 0, info.auxdata or 0


def available() -> bool:
    """Whether the compiled loop runs here (module docstring); checked once, then remembered, with
    the reason when not in `unavailable_reason()`."""
    if "available" not in _state:
        try:
            _state["reason"] = _load()
        except Exception as error:  # a numba that does not work with this numpy, say: the numpy bank runs
            _state["reason"] = f"{type(error).__name__}: {error}"
        _state["available"] = _state["reason"] is None
    return _state["available"]


def unavailable_reason() -> str | None:
    """Why `available()` is False (None when it is True)."""
    available()
    return _state["reason"]


def _load() -> str | None:
    """Import and check the compiled functions; None when usable, else why not."""
    try:
        import numba
    except ImportError:
        return "numba is not installed"
    if getattr(numba.config, "USING_SVML", False):
        return "numba uses Intel SVML here, whose sin and exp are not numpy's"
    try:
        loops = {"tanh": numpy_float64_loop(np.tanh, (8, 8)), "vecdot": numpy_float64_loop(np.vecdot)}
    except (AttributeError, TypeError, ValueError) as error:
        return f"numpy's float64 tanh or vecdot loop is not available as documented: {error}"
    import llvmlite.binding

    # The compiled functions call these loops by name (`_compiled_kernels.NUMPY_LOOP_SYMBOLS`); the
    # names are resolved when a function is linked, so a cached function gets this process's addresses.
    for name, (_, loop, context, auxdata) in loops.items():
        for suffix, address in (("loop", loop), ("context", context), ("auxdata", auxdata)):
            llvmlite.binding.add_symbol(f"rbf_controller_numpy_{name}_{suffix}", address)
    _state["numpy_loops"] = loops  # the capsules own the loops' data
    try:
        from rbf_controller.study import _compiled_kernels as kernels
    except RuntimeError as error:  # numba's "cannot cache function": no writable cache directory
        if "cannot cache" not in str(error):
            raise
        # A read-only install and no writable user cache: compile into a directory of this run.
        numba.config.CACHE_DIR = tempfile.mkdtemp(prefix="rbf_controller-numba-")
        atexit.register(shutil.rmtree, numba.config.CACHE_DIR, ignore_errors=True)
        from rbf_controller.study import _compiled_kernels as kernels
    rng = np.random.default_rng(0)
    sample = np.concatenate([rng.uniform(-400.0, 400.0, 4000), rng.normal(0.0, 1.0, 4000),
                             [0.0, -0.0, 1e-300, -1e-300, 5e-324, 20.0, -20.0, np.inf, -np.inf, np.nan]])
    out = np.empty_like(sample)
    kernels.numpy_tanh(sample, out)
    if not np.array_equal(out.view(np.int64), np.tanh(sample).view(np.int64)):
        return "numpy's tanh loop called directly disagrees with np.tanh"
    # sin, exp, sqrt and rint are compiled as libm's: numpy's must be the same here (not, e.g.,
    # numpy's own SIMD kernels on a CPU with AVX-512).
    x = np.concatenate([rng.uniform(-4.0, 4.0, 20000), -np.square(rng.uniform(-6.0, 6.0, 20000)),
                        rng.uniform(-40.0, 0.0, 20000), rng.uniform(-2000.0, 2000.0, 2000) + 0.5])
    compiled = np.empty((4, x.size))
    kernels.elementary(x, compiled)
    with np.errstate(over="ignore"):  # exp of the rint sample overflows to inf, in both
        for row, name, function in zip(compiled, ("sin", "exp", "sqrt", "rint"),
                                       (np.sin, np.exp, lambda v: np.sqrt(np.abs(v)), np.rint)):
            if not np.array_equal(row.view(np.int64), function(x).view(np.int64)):
                return f"numpy's {name} is not libm's here"
    # The plant's one-lane form compiled is the interpreted one, bit for bit (also after an edit of
    # sim_plant/joint.py: numba's cache of this module's functions does not follow that file).
    from sim_plant.joint import LaneConstants, hold_one_lane

    out = np.empty(3)
    for position, velocity, pwm in zip(rng.uniform(-3.0, 3.0, 500), rng.normal(0.0, 4.0, 500),
                                       np.concatenate([rng.uniform(-1.5, 1.5, 499), [np.nan]])):
        lane = LaneConstants(1.2, 2.5, 2.2e-4, 50.0, 0.3, 0.05, -2.5, 2.5, 5e-4, 4)
        kernels.plant_lane(lane, position, velocity, pwm, out)
        if out.tobytes() != np.array(hold_one_lane(lane, position, velocity, pwm)).tobytes():
            return ("the compiled plant differs from sim_plant.joint.hold_one_lane (numba's cache of "
                    "rbf_controller/study/_compiled_kernels.py older than sim_plant/joint.py? delete its *.nbi/*.nbc)")
    for neurons in (2, 6, 16, 24):
        a, b = rng.normal(0.0, 3.0, (12, neurons)), rng.normal(0.0, 1.0, (12, neurons))
        out = np.empty(12)
        kernels.vecdot(a, b, out)
        if not np.array_equal(out.view(np.int64), np.vecdot(a, b).view(np.int64)):
            return "numpy's vecdot loop called directly disagrees with np.vecdot"
    _state["kernels"] = kernels
    return None


def supports(core, plant) -> bool:
    """Whether the loop computes this bank: the single link's model (GravityLinks), the
    estimator's prepared same-shape path (positive finite bounds), the known kernels, a float dt."""
    estimator = core.estimator
    return (type(core.model) is GravityLinks
            and all(name in KERNEL_CODES for name in estimator.kernel_names)
            and isinstance(core.dt, float) and 0.0 <= core.dt <= 1.0 and plant.lanes == estimator.n_joints
            and _controller_operands(core) is not None)


def _controller_operands(core) -> ControllerOperands | None:
    """The controller's per-lane operands, as ControllerCore.step and RBFEstimator use them (the
    estimator's prepared arrays, `RBFEstimator.arrays()`); None when the
    estimator does not take its prepared same-shape path (a bound that is not positive and finite:
    the numpy bank runs)."""
    estimator, lanes = core.estimator, core.estimator.n_joints
    arrays = estimator.arrays()
    if not arrays.same_shape:
        return None

    def per_lane(values):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(values, dtype=float), (lanes,)))

    # G/M exactly: drift_acceleration(q) = (G/M)·sin(q), and sin(π/2) is 1.0 in float64.
    gravity_acceleration_peak = core.model.drift_acceleration(np.full(lanes, math.pi / 2), np.zeros(lanes))
    return ControllerOperands(per_lane(core.lam), per_lane(arrays.inverse_s_scale), np.ascontiguousarray(arrays.centres),
            per_lane(arrays.inverse_width), arrays.active.astype(float),
            np.array([KERNEL_CODES[k] for k in arrays.kernel_names], dtype=np.int64),
            per_lane(gravity_acceleration_peak), per_lane(core.model.inertia(None)), per_lane(core.torque_per_pwm),
            per_lane(-core.pwm_limit), per_lane(core.pwm_limit), per_lane(core.s_bound),
            per_lane(core.dt * arrays.eta), per_lane(arrays.boundary_sq), per_lane(arrays.ball_radius),
            not arrays.active.all(), per_lane(core.guard_low), per_lane(core.guard_high))


def run(core, plant, reference_position, reference_velocity, reference_acceleration, log: dict,
        velocity_filter=None, progress: Callable[[int, int], None] | None = None, report_every: int = 0) -> None:
    """Fill `log` ({name: (lanes, samples)}: position, velocity and the ControlStep fields) with
    the closed loop of `closed_loop.simulate`, from the plant's initial state and zero weights.

    The reference arrays have shape (samples, lanes); `velocity_filter` is a
    core.velocity.FilteredDifference or None; `progress(done, samples)` every `report_every`.
    """
    kernels = _state["kernels"]
    samples, lanes = reference_position.shape
    noise = MeasurementNoise(*plant.measurement_noise(samples))
    filtered = velocity_filter is not None
    velocity_filter = VelocityFilter(filtered, core.dt, velocity_filter.time_constant if filtered else 0.0)
    reference = Reference(reference_position, reference_velocity, reference_acceleration)
    initial = plant.initial_state()
    state = LoopState(np.array(initial.position, dtype=float), np.array(initial.velocity, dtype=float),
                      core.estimator.initial_weights(), np.zeros(lanes), np.zeros(lanes))
    records = (plant.lane_parameters(), noise, velocity_filter, _controller_operands(core), reference, state,
               Log(*(log[name] for name in Log._fields)))
    step = report_every if progress is not None and report_every > 0 else samples
    for start in range(0, samples, step):
        stop = min(samples, start + step)
        kernels.closed_loop(start, stop, *records)
        if progress is not None and report_every > 0 and stop % report_every == 0:
            progress(stop, samples)
