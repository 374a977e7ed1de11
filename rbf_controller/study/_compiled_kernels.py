"""The numba functions of `compiled_loop` (imported only where numba is; see its docstring).

Each stage is a loop over lanes that does, element by element, what the numpy bank's calls do to
whole arrays, in their order: sim_plant.joint.SimulatedJoint.measure and step, core.velocity.
FilteredDifference.update, core.control_law.ControllerCore.step, core.estimator.RBFEstimator
features, estimate and adapt. Where the numpy code decides for the whole bank (a row on the
sphere, a row outside the ball) the same decision is taken for the whole bank here. tanh and
vecdot are numpy's own loops, called by the symbols `compiled_loop` registers (it gets them from
numpy's documented low-level access and checks them against np.tanh and np.vecdot before any of
these functions runs).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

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


# The plant's one-lane form compiled: the function the plant node runs interpreted.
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


@njit(cache=True)
def closed_loop(start, stop, dt, filtered, time_constant,
                plant_torque_per_pwm, gravity_peak, velocity_gain, inverse_smoothing, coulomb, viscous,
                position_min, position_max, resolution, substep, substeps,
                position_noise, position_noisy, velocity_noise, velocity_noisy,
                lam, inverse_s_scale, centres, inverse_width, active, kernel_code, gravity_acceleration_peak,
                inertia, torque_per_pwm, lowest_pwm, highest_pwm, s_bound, dt_eta, boundary_sq, ball_radius, padded,
                reference_position, reference_velocity, reference_acceleration,
                position, velocity, weights, last_position, filter_velocity,
                log_position, log_velocity, log_error, log_error_rate, log_combined_error,
                log_disturbance_estimate, log_weight_norm, log_torque, log_pwm):
    """Control periods start..stop-1 of closed_loop.simulate's loop; the plant state (position,
    velocity), the weights and the velocity filter's state are updated in place."""
    lanes, neurons = weights.shape
    phi = np.empty((lanes, neurons))
    increment = np.empty((lanes, neurons))
    estimate, norm_sq, radial, updated_norm_sq = np.empty(lanes), np.empty(lanes), np.empty(lanes), np.empty(lanes)
    arguments = np.empty(3, np.intp)
    dimensions = np.empty(2, np.intp)
    steps = np.full(5, 8, np.intp)
    for k in range(start, stop):
        # --- measure (SimulatedJoint.measure), velocity filter, errors, features φ
        for i in range(lanes):
            q = position[i]
            if position_noisy[i]:
                q = q + position_noise[k, i]
            if resolution[i] != 0.0:
                q = np.rint(q / resolution[i]) * resolution[i]
            q_dot = velocity[i]
            if velocity_noisy[i]:
                q_dot = q_dot + velocity_noise[k, i]
            if filtered:
                if k == 0:
                    q_dot = filter_velocity[i]
                else:
                    q_dot = filter_velocity[i] + (q - last_position[i] - dt * filter_velocity[i]) / (time_constant + dt)
                    filter_velocity[i] = q_dot
                last_position[i] = q
            error = q - reference_position[k, i]
            error_rate = q_dot - reference_velocity[k, i]
            s = error_rate + lam[i] * error
            s_bar = s * inverse_s_scale[i]
            if not s_bar >= -1.0:  # fmax(x, -1): NaN gives -1
                s_bar = -1.0
            if s_bar > 1.0:
                s_bar = 1.0
            code = kernel_code[i]
            for j in range(neurons):
                value = _kernel(code, (s_bar - centres[i, j]) * inverse_width[i])
                if padded:
                    value = value * active[i, j]
                phi[i, j] = value
            log_position[i, k] = q
            log_velocity[i, k] = q_dot
            log_error[i, k] = error
            log_error_rate[i, k] = error_rate
            log_combined_error[i, k] = s
        # --- d^ = w·φ, the law, PWM, the raw adaptation step (RBFEstimator.estimate, ControllerCore.step)
        _vecdot(weights, phi, estimate, arguments, dimensions, steps)
        _vecdot(weights, weights, norm_sq, arguments, dimensions, steps)
        any_on_sphere = False
        for i in range(lanes):
            q = log_position[i, k]
            error_rate = log_error_rate[i, k]
            s = log_combined_error[i, k]
            drift = gravity_acceleration_peak[i] * math.sin(q)
            torque = inertia[i] * (reference_acceleration[k, i] - drift - estimate[i] - lam[i] * (error_rate + s))
            pwm = torque / torque_per_pwm[i]
            if pwm != pwm:
                pwm = 0.0
            else:
                if pwm < lowest_pwm[i]:
                    pwm = lowest_pwm[i]
                if pwm > highest_pwm[i]:
                    pwm = highest_pwm[i]
            adapted = s
            if not abs(s) <= s_bound[i]:  # NaN too: PWM 0, no adaptation
                pwm = 0.0
                adapted = 0.0
            gain = dt_eta[i] * adapted
            for j in range(neurons):
                increment[i, j] = gain * phi[i, j]
            if norm_sq[i] >= boundary_sq[i]:
                any_on_sphere = True
            log_disturbance_estimate[i, k] = estimate[i]
            log_torque[i, k] = torque
            log_pwm[i, k] = pwm
        # --- adapt (RBFEstimator.adapt): projection, update, back onto the ball
        if any_on_sphere:
            _vecdot(weights, increment, radial, arguments, dimensions, steps)
            for i in range(lanes):
                coefficient = 0.0
                if norm_sq[i] >= boundary_sq[i] and radial[i] > 0.0:
                    coefficient = radial[i] / norm_sq[i]
                for j in range(neurons):
                    increment[i, j] = increment[i, j] - coefficient * weights[i, j]
        for i in range(lanes):
            for j in range(neurons):
                weights[i, j] = weights[i, j] + increment[i, j]
        _vecdot(weights, weights, updated_norm_sq, arguments, dimensions, steps)
        any_outside = False
        for i in range(lanes):
            norm = math.sqrt(updated_norm_sq[i])
            log_weight_norm[i, k] = norm
            if not norm <= ball_radius[i]:
                any_outside = True
        if any_outside:
            for i in range(lanes):
                norm = log_weight_norm[i, k]
                if not math.isfinite(norm):
                    for j in range(neurons):
                        weights[i, j] = 0.0
                    norm = 0.0
                radius = ball_radius[i]
                scale = radius / (norm if norm > radius else radius)
                for j in range(neurons):
                    weights[i, j] = weights[i, j] * scale
                log_weight_norm[i, k] = norm if norm < radius else radius
        # --- the plant holds PWM over the period (SimulatedJoint.step, lane by lane)
        for i in range(lanes):
            lane = joint.LaneConstants(plant_torque_per_pwm[i], gravity_peak[i], velocity_gain[i], inverse_smoothing[i],
                                       coulomb[i], viscous[i], position_min[i], position_max[i], substep, substeps)
            position[i], velocity[i], _ = hold_one_lane(lane, position[i], velocity[i], log_pwm[i, k])
