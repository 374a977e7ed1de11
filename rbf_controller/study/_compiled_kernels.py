"""The numba functions of `compiled_loop` (imported only where numba is; see its docstring).

One function per stage of a control period, called by `closed_loop` in the numpy bank's order:
`measure` (SimulatedJoint.measure), `filter_velocity` (core.velocity.FilteredDifference.update),
`features` (the errors of core.control_law.ControllerCore.step, core.estimator.RBFEstimator.
features), `law` (RBFEstimator.estimate, the torque and PWM of ControllerCore.step, the raw
adaptation step), `adapt` (RBFEstimator.adapt) and `hold` (SimulatedJoint.step, by the pieces
of the plant's one-lane form sim_plant.joint.hold_one_lane compiled, lane by lane). Each does, element by
element, what the numpy bank's calls do to whole arrays, in their order. Their operands are
records, NamedTuples read by field name: compiled_loop's ControllerOperands, MeasurementNoise,
VelocityFilter, Reference, LoopState and Log, and sim_plant.joint.LaneParameters. Where the
numpy code decides for the whole bank (a row on the sphere, a row outside the ball) the same
decision is taken for the whole bank here. tanh and vecdot are numpy's own loops, called by the
symbols `compiled_loop` registers (it gets them from numpy's documented low-level access and
checks them against np.tanh and np.vecdot before any of these functions runs).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic, overload, register_jitable

from sim_plant import joint


def _numpy_loop_call(name: str):
    """An intrinsic f(data, dimensions, strides) that calls numpy's float64 loop of ufunc `name`
    (compiled_loop.numpy_float64_loop) as numpy does: loop(context, data, dimensions, strides,
    auxdata), the three arguments addresses of its intp arrays. The loop, its context and auxdata
    are the symbols rbf_controller_numpy_<name>_loop, _context and _auxdata, which compiled_loop
    registers with LLVM before any of these functions runs."""

    @intrinsic
    def call(typingctx, data, dimensions, strides):
        signature = types.int32(types.intp, types.intp, types.intp)

        def codegen(context, builder, sig, args):
            pointer = ir.IntType(8).as_pointer()
            function_type = ir.FunctionType(ir.IntType(32), [pointer] * 5)
            loop = cgutils.get_or_insert_function(builder.module, function_type, f"rbf_controller_numpy_{name}_loop")
            # The context and auxdata symbols are addresses; declared as external bytes, their
            # addresses are those pointers.
            loop_context, auxdata = (cgutils.add_global_variable(builder.module, ir.IntType(8),
                                                                 f"rbf_controller_numpy_{name}_{part}")
                                     for part in ("context", "auxdata"))
            loop_context.linkage = auxdata.linkage = "external"
            return builder.call(loop, [loop_context] + [builder.inttoptr(a, pointer) for a in args] + [auxdata])

        return signature, codegen

    return call


_tanh_loop = _numpy_loop_call("tanh")
_vecdot_loop = _numpy_loop_call("vecdot")


@intrinsic
def _tanh_of(typingctx, x):
    """np.tanh(x) of one float64 by numpy's float64 tanh loop on a one-element vector (operands,
    dimensions and strides on the stack), as np.tanh computes it on a Python float."""
    signature = types.float64(types.float64)

    def codegen(context, builder, sig, args):
        double, intp, pointer = ir.DoubleType(), ir.IntType(64), ir.IntType(8).as_pointer()
        values = cgutils.alloca_once(builder, double, size=2)  # [x, tanh(x)]
        data = cgutils.alloca_once(builder, pointer, size=2)
        dimensions = cgutils.alloca_once(builder, intp, size=1)
        strides = cgutils.alloca_once(builder, intp, size=2)
        builder.store(args[0], values)
        result = builder.gep(values, [ir.Constant(intp, 1)])
        builder.store(builder.bitcast(values, pointer), data)
        builder.store(builder.bitcast(result, pointer), builder.gep(data, [ir.Constant(intp, 1)]))
        builder.store(ir.Constant(intp, 1), dimensions)
        builder.store(ir.Constant(intp, 8), strides)
        builder.store(ir.Constant(intp, 8), builder.gep(strides, [ir.Constant(intp, 1)]))
        function_type = ir.FunctionType(ir.IntType(32), [pointer] * 5)
        loop = cgutils.get_or_insert_function(builder.module, function_type, "rbf_controller_numpy_tanh_loop")
        loop_context, auxdata = (cgutils.add_global_variable(builder.module, ir.IntType(8),
                                                             f"rbf_controller_numpy_tanh_{part}")
                                 for part in ("context", "auxdata"))
        loop_context.linkage = auxdata.linkage = "external"
        builder.call(loop, [loop_context, builder.bitcast(data, pointer), builder.bitcast(dimensions, pointer),
                            builder.bitcast(strides, pointer), auxdata])
        return builder.load(result)

    return signature, codegen


@overload(joint.numpy_tanh)
def _numpy_tanh_compiled(x):
    """sim_plant.joint.numpy_tanh compiled: numpy's own tanh loop, not libm's tanh."""
    def numpy_tanh(x):
        return _tanh_of(x)

    return numpy_tanh


# The plant's one-lane form compiled: the functions the plant node runs interpreted, compiled
# wherever compiled code calls them.
for _piece in (joint.motor_torque_one_lane, joint.substep_one_lane, joint.end_stop_one_lane):
    register_jitable(_piece)
hold_one_lane = njit(cache=True)(joint.hold_one_lane)


@njit(cache=True)
def plant_lane(lane, position, velocity, pwm, out):
    """out[0:3] = hold_one_lane(lane, position, velocity, pwm), for compiled_loop's check."""
    out[0], out[1], out[2] = hold_one_lane(lane, position, velocity, pwm)


@njit(cache=True)
def numpy_tanh(x, out):
    """out = np.tanh(x) by numpy's float64 tanh loop, x and out contiguous float64 of one size."""
    data = np.empty(2, np.intp)
    dimensions = np.empty(1, np.intp)
    strides = np.full(2, 8, np.intp)
    data[0], data[1], dimensions[0] = x.ctypes.data, out.ctypes.data, x.size
    _tanh_loop(data.ctypes.data, dimensions.ctypes.data, strides.ctypes.data)


@njit(cache=True)
def vecdot(a, b, out):
    """out = np.vecdot(a, b) by numpy's float64 vecdot loop (a, b C-contiguous)."""
    _vecdot(a, b, out, np.empty(3, np.intp), np.empty(2, np.intp), np.empty(5, np.intp))


@njit(cache=True)
def _vecdot(a, b, out, data, dimensions, strides):
    """out[i] = np.vecdot(a, b)[i] by numpy's float64 vecdot loop: a, b C-contiguous
    (lanes, neurons), out (lanes,); `data` intp (3,), `dimensions` (2,), `strides` (5,) scratch."""
    data[0], data[1], data[2] = a.ctypes.data, b.ctypes.data, out.ctypes.data
    dimensions[0], dimensions[1] = a.shape[0], a.shape[1]
    strides[0], strides[1], strides[2], strides[3], strides[4] = 8 * a.shape[1], 8 * b.shape[1], 8, 8, 8
    _vecdot_loop(data.ctypes.data, dimensions.ctypes.data, strides.ctypes.data)


@njit(cache=True)
def elementary(x, out):
    """out[0] = sin(x), out[1] = exp(x), out[2] = sqrt(|x|), out[3] = rint(x) as the loop computes them."""
    for i in range(x.size):
        out[0, i] = math.sin(x[i])
        out[1, i] = math.exp(x[i])
        out[2, i] = math.sqrt(abs(x[i]))
        out[3, i] = np.rint(x[i])


@njit(cache=True)
def _kernel(code, rho):
    """κ(ρ) as core.kernels computes it: gaussian exp(-ρ²), laplacian exp(-|ρ|), imq 1/sqrt(1+ρ²), none 0."""
    if code == 1:
        return math.exp(-(rho * rho))
    if code == 2:
        return math.exp(-abs(rho))
    if code == 3:
        return 1.0 / math.sqrt(1.0 + rho * rho)
    return 0.0


class Scratch(NamedTuple):
    """closed_loop's working arrays, made once per call: φ and the adaptation increment (lanes,
    neurons); d^, ‖w‖², w·Δw and the updated ‖w‖² (lanes,); the vecdot loop's operand addresses,
    dimensions and strides (intp (3,), (2,), (5,)); the plant's motor torque, the friction's tanh
    argument and its tanh (lanes,), and the tanh loop's operands (intp (2,), (1,), (2,))."""

    phi: np.ndarray
    increment: np.ndarray
    estimate: np.ndarray
    norm_sq: np.ndarray
    radial: np.ndarray
    updated_norm_sq: np.ndarray
    vecdot_data: np.ndarray
    vecdot_dimensions: np.ndarray
    vecdot_strides: np.ndarray
    motor_torque: np.ndarray
    friction_argument: np.ndarray
    friction_tanh: np.ndarray
    tanh_data: np.ndarray
    tanh_dimensions: np.ndarray
    tanh_strides: np.ndarray


@njit(cache=True)
def closed_loop(start, stop, plant, noise, velocity_filter, controller, reference, state, log):
    """Control periods start..stop-1 of closed_loop.simulate's loop, stage after stage as the
    numpy bank runs them; `state` (the plant's position and velocity, the weights, the velocity
    filter's) is updated in place and `log` filled at columns start..stop-1. The records are
    compiled_loop's (plant: sim_plant.joint.LaneParameters)."""
    lanes, neurons = state.weights.shape
    scratch = Scratch(np.empty((lanes, neurons)), np.empty((lanes, neurons)), np.empty(lanes), np.empty(lanes),
                      np.empty(lanes), np.empty(lanes), np.empty(3, np.intp), np.empty(2, np.intp),
                      np.full(5, 8, np.intp), np.empty(lanes), np.empty(lanes), np.empty(lanes),
                      np.empty(2, np.intp), np.empty(1, np.intp), np.full(2, 8, np.intp))
    scratch.tanh_data[0], scratch.tanh_data[1] = scratch.friction_argument.ctypes.data, scratch.friction_tanh.ctypes.data
    scratch.tanh_dimensions[0] = lanes
    for k in range(start, stop):
        measure(k, plant, noise, state, log)
        filter_velocity(k, velocity_filter, state, log)
        features(k, controller, reference, log, scratch)
        on_sphere = law(k, controller, reference, state, log, scratch)
        adapt(k, controller, state, log, scratch, on_sphere)
        hold(k, plant, state, log, scratch)


@njit(cache=True)
def _vecdot_rows(a, b, out, scratch):
    """out = np.vecdot(a, b) for (lanes, neurons) a and b, by numpy's loop, with scratch's operands."""
    _vecdot(a, b, out, scratch.vecdot_data, scratch.vecdot_dimensions, scratch.vecdot_strides)


@njit(cache=True)
def measure(k, plant, noise, state, log):
    """SimulatedJoint.measure: log.position and log.velocity[:, k], the driver's reading of the
    true state (noise added where the lane has it, the position quantised to the encoder)."""
    for i in range(state.position.size):
        q = state.position[i]
        if noise.position_noisy[i]:
            q = q + noise.position[k, i]
        if plant.resolution[i] != 0.0:
            q = np.rint(q / plant.resolution[i]) * plant.resolution[i]
        q_dot = state.velocity[i]
        if noise.velocity_noisy[i]:
            q_dot = q_dot + noise.velocity[k, i]
        log.position[i, k] = q
        log.velocity[i, k] = q_dot


@njit(cache=True)
def filter_velocity(k, velocity_filter, state, log):
    """core.velocity.FilteredDifference.update, when the filter is on: log.velocity[:, k] becomes
    the estimate from the measured positions; the filter's state is updated."""
    if not velocity_filter.on:
        return
    dt, time_constant = velocity_filter.dt, velocity_filter.time_constant
    for i in range(state.position.size):
        q = log.position[i, k]
        if k == 0:
            q_dot = state.filter_velocity[i]
        else:
            q_dot = state.filter_velocity[i] + (q - state.last_position[i] - dt * state.filter_velocity[i]) / (
                time_constant + dt)
            state.filter_velocity[i] = q_dot
        state.last_position[i] = q
        log.velocity[i, k] = q_dot


@njit(cache=True)
def features(k, controller, reference, log, scratch):
    """The errors e, e' and s (ControllerCore.step) into log[:, k], and φ (RBFEstimator.features)
    into scratch.phi."""
    c, phi = controller, scratch.phi
    lanes, neurons = phi.shape
    for i in range(lanes):
        error = log.position[i, k] - reference.position[k, i]
        error_rate = log.velocity[i, k] - reference.velocity[k, i]
        s = error_rate + c.lam[i] * error
        s_bar = s * c.inverse_s_scale[i]
        if not s_bar >= -1.0:  # fmax(x, -1): NaN gives -1
            s_bar = -1.0
        if s_bar > 1.0:
            s_bar = 1.0
        code = c.kernel_code[i]
        for j in range(neurons):
            value = _kernel(code, (s_bar - c.centres[i, j]) * c.inverse_width[i])
            if c.padded:
                value = value * c.active[i, j]
            phi[i, j] = value
        log.error[i, k] = error
        log.error_rate[i, k] = error_rate
        log.combined_error[i, k] = s


@njit(cache=True)
def law(k, controller, reference, state, log, scratch):
    """d^ = w·φ (RBFEstimator.estimate), the torque and the PWM (ControllerCore.step) into
    log[:, k], the raw adaptation step dt·η·s·φ into scratch.increment (none where s is beyond its
    bound or NaN, or where the limit guard cuts an outward command, which also command PWM 0);
    ‖w‖² into scratch.norm_sq. Returns whether a row of
    weights is on its sphere (then adapt projects the step)."""
    c, weights, phi, increment = controller, state.weights, scratch.phi, scratch.increment
    lanes, neurons = weights.shape
    _vecdot_rows(weights, phi, scratch.estimate, scratch)
    _vecdot_rows(weights, weights, scratch.norm_sq, scratch)
    any_on_sphere = False
    for i in range(lanes):
        error_rate = log.error_rate[i, k]
        s = log.combined_error[i, k]
        drift = c.gravity_acceleration_peak[i] * math.sin(log.position[i, k])
        torque = c.inertia[i] * (reference.acceleration[k, i] - drift - scratch.estimate[i] - c.lam[i] * (error_rate + s))
        pwm = torque / c.torque_per_pwm[i]
        if pwm != pwm:
            pwm = 0.0
        else:
            if pwm < c.lowest_pwm[i]:
                pwm = c.lowest_pwm[i]
            if pwm > c.highest_pwm[i]:
                pwm = c.highest_pwm[i]
        adapted = s
        position = log.position[i, k]
        guarded = (position > c.guard_high[i] and pwm > 0.0) or (position < c.guard_low[i] and pwm < 0.0)
        if guarded:  # the limit guard: an outward command in the margin, PWM 0 and no adaptation
            pwm = 0.0
            adapted = 0.0
        if not abs(s) <= c.s_bound[i]:  # NaN too: PWM 0, no adaptation
            pwm = 0.0
            adapted = 0.0
        gain = c.dt_eta[i] * adapted
        for j in range(neurons):
            increment[i, j] = gain * phi[i, j]
        if scratch.norm_sq[i] >= c.boundary_sq[i]:
            any_on_sphere = True
        log.disturbance_estimate[i, k] = scratch.estimate[i]
        log.torque[i, k] = torque
        log.pwm[i, k] = pwm
        log.limit_guard[i, k] = 1.0 if guarded else 0.0
    return any_on_sphere


@njit(cache=True)
def adapt(k, controller, state, log, scratch, any_on_sphere):
    """RBFEstimator.adapt: on the sphere the outward part of the step is removed, the weights are
    updated in place, and a row outside the ball is pulled back onto it (a non-finite row reset to
    zero); ‖w‖ after the step into log.weight_norm[:, k]. Where the numpy code decides for the
    whole bank (a row on the sphere, a row outside the ball) so does this."""
    c, weights, increment = controller, state.weights, scratch.increment
    lanes, neurons = weights.shape
    norm_sq, radial = scratch.norm_sq, scratch.radial
    if any_on_sphere:
        _vecdot_rows(weights, increment, radial, scratch)
        for i in range(lanes):
            coefficient = 0.0
            if norm_sq[i] >= c.boundary_sq[i] and radial[i] > 0.0:
                coefficient = radial[i] / norm_sq[i]
            for j in range(neurons):
                increment[i, j] = increment[i, j] - coefficient * weights[i, j]
    for i in range(lanes):
        for j in range(neurons):
            weights[i, j] = weights[i, j] + increment[i, j]
    _vecdot_rows(weights, weights, scratch.updated_norm_sq, scratch)
    any_outside = False
    for i in range(lanes):
        norm = math.sqrt(scratch.updated_norm_sq[i])
        log.weight_norm[i, k] = norm
        if not norm <= c.ball_radius[i]:
            any_outside = True
    if any_outside:
        for i in range(lanes):
            norm = log.weight_norm[i, k]
            if not math.isfinite(norm):
                for j in range(neurons):
                    weights[i, j] = 0.0
                norm = 0.0
            radius = c.ball_radius[i]
            scale = radius / (norm if norm > radius else radius)
            for j in range(neurons):
                weights[i, j] = weights[i, j] * scale
            log.weight_norm[i, k] = norm if norm < radius else radius


@njit(cache=True)
def _lane(plant, i):
    """Lane i's LaneConstants from the plant's LaneParameters."""
    return joint.LaneConstants(plant.torque_per_pwm[i], plant.gravity_peak[i], plant.velocity_gain[i],
                               plant.inverse_smoothing[i], plant.coulomb_friction[i], plant.viscous_friction[i],
                               plant.position_min[i], plant.position_max[i], plant.substep, plant.substeps)


@njit(cache=True)
def hold(k, plant, state, log, scratch):
    """SimulatedJoint.step: each lane holds its PWM log.pwm[:, k] over the period, by the pieces of
    the plant's one-lane form (sim_plant.joint.hold_one_lane) compiled, lane after lane, each
    substep's tanh on the lane vector (numpy's loop); state's position and velocity in place."""
    lanes = state.position.size
    for i in range(lanes):
        scratch.motor_torque[i] = joint.motor_torque_one_lane(_lane(plant, i), log.pwm[i, k])
    for _ in range(plant.substeps):
        for i in range(lanes):
            scratch.friction_argument[i] = state.velocity[i] * plant.inverse_smoothing[i]  # as hold_one_lane
        _tanh_loop(scratch.tanh_data.ctypes.data, scratch.tanh_dimensions.ctypes.data, scratch.tanh_strides.ctypes.data)
        for i in range(lanes):
            state.position[i], state.velocity[i] = joint.substep_one_lane(
                _lane(plant, i), state.position[i], state.velocity[i], scratch.motor_torque[i], scratch.friction_tanh[i])
    for i in range(lanes):
        state.position[i], state.velocity[i] = joint.end_stop_one_lane(_lane(plant, i), state.position[i], state.velocity[i])
