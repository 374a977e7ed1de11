"""The numba functions of `compiled_loop` (imported only where numba is; see its docstring).

Each stage is a loop over lanes that does, element by element, what the numpy bank's calls do to
whole arrays, in their order: sim_plant.joint.SimulatedJoint.measure and step, core.velocity.
FilteredDifference.update, core.control_law.ControllerCore.step, core.estimator.RBFEstimator
features, estimate and adapt. Where the numpy code decides for the whole bank (a row on the
sphere, a row outside the ball) the same decision is taken for the whole bank here. tanh and
vecdot are numpy's own loops, called through their addresses (`compiled_loop` finds and checks
them): a wrong address or argument layout here is a crash, not an exception.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


@intrinsic
def _call_loop(typingctx, address, arguments, dimensions, steps):
    """Call the C function at `address` as a numpy inner loop: loop(args, dimensions, steps, NULL)."""
    signature = types.void(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, sig, args):
        pointer = ir.IntType(8).as_pointer()
        function_type = ir.FunctionType(ir.VoidType(), [pointer, pointer, pointer, pointer])
        function = builder.inttoptr(args[0], function_type.as_pointer())
        builder.call(function, [builder.inttoptr(a, pointer) for a in args[1:]] + [pointer(None)])
        return context.get_dummy_value()

    return signature, codegen


@njit(cache=True)
def numpy_loop(address, x, out):
    """out = f(x) by the numpy inner loop at `address` (float64 → float64), x and out contiguous."""
    arguments = np.empty(2, np.int64)
    dimensions = np.empty(1, np.int64)
    steps = np.full(2, 8, np.int64)
    arguments[0], arguments[1], dimensions[0] = x.ctypes.data, out.ctypes.data, x.size
    _call_loop(address, arguments.ctypes.data, dimensions.ctypes.data, steps.ctypes.data)


@njit(cache=True)
def vecdot(address, a, b, out):
    """out = np.vecdot(a, b) by numpy's float64 vecdot loop at `address` (a, b C-contiguous)."""
    _vecdot(address, a, b, out, np.empty(3, np.int64), np.empty(2, np.int64), np.empty(5, np.int64))


@njit(cache=True)
def _vecdot(address, a, b, out, arguments, dimensions, steps):
    """out[i] = np.vecdot(a, b)[i] by numpy's float64 vecdot loop at `address`: a, b C-contiguous
    (lanes, neurons), out (lanes,); `arguments` int64 (3,), `dimensions` (2,), `steps` (5,) scratch."""
    arguments[0], arguments[1], arguments[2] = a.ctypes.data, b.ctypes.data, out.ctypes.data
    dimensions[0], dimensions[1] = a.shape[0], a.shape[1]
    steps[0], steps[1], steps[2], steps[3], steps[4] = 8 * a.shape[1], 8 * b.shape[1], 8, 8, 8
    _call_loop(address, arguments.ctypes.data, dimensions.ctypes.data, steps.ctypes.data)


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
def closed_loop(start, stop, tanh_address, vecdot_address, dt, filtered, time_constant,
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
    motor_torque = np.empty(lanes)
    friction_argument = np.empty(lanes)
    friction_tanh = np.empty(lanes)
    arguments = np.empty(3, np.int64)
    dimensions = np.empty(2, np.int64)
    steps = np.full(5, 8, np.int64)
    tanh_arguments = np.empty(2, np.int64)
    tanh_dimensions = np.empty(1, np.int64)
    tanh_steps = np.full(2, 8, np.int64)
    tanh_arguments[0], tanh_arguments[1], tanh_dimensions[0] = friction_argument.ctypes.data, friction_tanh.ctypes.data, lanes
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
        _vecdot(vecdot_address, weights, phi, estimate, arguments, dimensions, steps)
        _vecdot(vecdot_address, weights, weights, norm_sq, arguments, dimensions, steps)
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
            _vecdot(vecdot_address, weights, increment, radial, arguments, dimensions, steps)
            for i in range(lanes):
                coefficient = 0.0
                if norm_sq[i] >= boundary_sq[i] and radial[i] > 0.0:
                    coefficient = radial[i] / norm_sq[i]
                for j in range(neurons):
                    increment[i, j] = increment[i, j] - coefficient * weights[i, j]
        for i in range(lanes):
            for j in range(neurons):
                weights[i, j] = weights[i, j] + increment[i, j]
        _vecdot(vecdot_address, weights, weights, updated_norm_sq, arguments, dimensions, steps)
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
        # --- the plant holds PWM over the period (SimulatedJoint.step)
        for i in range(lanes):
            duty = log_pwm[i, k]
            if duty != duty:
                duty = 0.0
            elif duty < -1.0:
                duty = -1.0
            elif duty > 1.0:
                duty = 1.0
            motor_torque[i] = plant_torque_per_pwm[i] * duty
        for _ in range(substeps):
            for i in range(lanes):
                friction_argument[i] = velocity[i] * inverse_smoothing[i]
            # numpy's own tanh on the lane vector: its bits, not libm's (compiled_loop docstring)
            _call_loop(tanh_address, tanh_arguments.ctypes.data, tanh_dimensions.ctypes.data, tanh_steps.ctypes.data)
            for i in range(lanes):
                gravity = math.sin(position[i]) * gravity_peak[i]
                friction = friction_tanh[i] * coulomb[i]
                friction = friction - gravity
                friction = friction + velocity[i] * viscous[i]
                friction = motor_torque[i] - friction
                velocity[i] = velocity[i] + friction * velocity_gain[i]
                position[i] = position[i] + velocity[i] * substep
        for i in range(lanes):
            if position[i] < position_min[i]:
                position[i] = position_min[i]
                if velocity[i] < 0.0:
                    velocity[i] = 0.0
            elif position[i] > position_max[i]:
                position[i] = position_max[i]
                if velocity[i] > 0.0:
                    velocity[i] = 0.0
