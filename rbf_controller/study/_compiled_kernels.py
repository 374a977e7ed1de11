"""The numba functions of `compiled_loop` (imported only where numba is; see its docstring).

Each stage is a loop over lanes that does, element by element, what the numpy bank's calls do to
whole arrays, in their order: sim_plant.joint.SimulatedJoint.measure and step, core.velocity.
FilteredDifference.update, core.control_law.ControllerCore.step, core.estimator.RBFEstimator
features, estimate and adapt. Where the numpy code decides for the whole bank (a row on the
sphere, a row outside the ball) the same decision is taken for the whole bank here.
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
def closed_loop(start, stop, tanh_address, dt, filtered, time_constant,
                plant_torque_per_pwm, gravity_peak, velocity_gain, inverse_smoothing, coulomb, viscous,
                position_min, position_max, resolution, substep, substeps,
                position_noise, position_noisy, velocity_noise, velocity_noisy,
                lam, inverse_s_scale, centres, inverse_width, active, kernel_code, gravity_acceleration_peak,
                inertia, torque_per_pwm, lowest_pwm, highest_pwm, s_bound, dt_eta, boundary_sq, ball_radius, padded,
                reference_position, reference_velocity, reference_acceleration,
                position, velocity, weights, last_position, filter_velocity,
                log_position, log_velocity, log_error, log_error_rate, log_combined_error,
                log_disturbance_estimate, log_weight_norm, log_torque, log_pwm):
    """Control periods start..stop-1 of config.simulate's loop; the plant state (position,
    velocity), the weights and the velocity filter's state are updated in place."""
    lanes, neurons = weights.shape
    phi = np.empty((lanes, neurons))
    increment = np.empty((lanes, neurons))
    norm_sq = np.empty(lanes)
    adapted = np.empty(lanes)
    motor_torque = np.empty(lanes)
    friction_argument = np.empty(lanes)
    friction_tanh = np.empty(lanes)
    arguments = np.empty(2, np.int64)
    dimensions = np.empty(1, np.int64)
    steps = np.full(2, 8, np.int64)
    arguments[0], arguments[1], dimensions[0] = friction_argument.ctypes.data, friction_tanh.ctypes.data, lanes
    for k in range(start, stop):
        # --- measure (SimulatedJoint.measure), velocity filter, error, features, estimate, law
        any_on_sphere = False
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
            estimate = 0.0
            for j in range(neurons):
                value = _kernel(code, (s_bar - centres[i, j]) * inverse_width[i])
                if padded:
                    value = value * active[i, j]
                phi[i, j] = value
                estimate += weights[i, j] * value
            estimate = 0.0 + estimate
            drift = gravity_acceleration_peak[i] * math.sin(q)
            torque = inertia[i] * (reference_acceleration[k, i] - drift - estimate - lam[i] * (error_rate + s))
            pwm = torque / torque_per_pwm[i]
            if pwm != pwm:
                pwm = 0.0
            else:
                if pwm < lowest_pwm[i]:
                    pwm = lowest_pwm[i]
                if pwm > highest_pwm[i]:
                    pwm = highest_pwm[i]
            if abs(s) <= s_bound[i]:
                adapted[i] = s
            else:  # NaN too: PWM 0, no adaptation
                pwm = 0.0
                adapted[i] = 0.0
            gain = dt_eta[i] * adapted[i]
            total = 0.0
            for j in range(neurons):
                increment[i, j] = gain * phi[i, j]
                total += weights[i, j] * weights[i, j]
            norm_sq[i] = 0.0 + total
            if norm_sq[i] >= boundary_sq[i]:
                any_on_sphere = True
            log_position[k, i] = q
            log_velocity[k, i] = q_dot
            log_error[k, i] = error
            log_error_rate[k, i] = error_rate
            log_combined_error[k, i] = s
            log_disturbance_estimate[k, i] = estimate
            log_torque[k, i] = torque
            log_pwm[k, i] = pwm
        # --- adapt (RBFEstimator.adapt): projection, update, back onto the ball
        if any_on_sphere:
            for i in range(lanes):
                total = 0.0
                for j in range(neurons):
                    total += weights[i, j] * increment[i, j]
                radial = 0.0 + total
                coefficient = 0.0
                if norm_sq[i] >= boundary_sq[i] and radial > 0.0:
                    coefficient = radial / norm_sq[i]
                for j in range(neurons):
                    increment[i, j] = increment[i, j] - coefficient * weights[i, j]
        any_outside = False
        for i in range(lanes):
            total = 0.0
            for j in range(neurons):
                updated = weights[i, j] + increment[i, j]
                weights[i, j] = updated
                total += updated * updated
            norm = math.sqrt(0.0 + total)
            log_weight_norm[k, i] = norm
            if not norm <= ball_radius[i]:
                any_outside = True
        if any_outside:
            for i in range(lanes):
                norm = log_weight_norm[k, i]
                if not math.isfinite(norm):
                    for j in range(neurons):
                        weights[i, j] = 0.0
                    norm = 0.0
                radius = ball_radius[i]
                scale = radius / (norm if norm > radius else radius)
                for j in range(neurons):
                    weights[i, j] = weights[i, j] * scale
                log_weight_norm[k, i] = norm if norm < radius else radius
        # --- the plant holds PWM over the period (SimulatedJoint.step)
        for i in range(lanes):
            duty = log_pwm[k, i]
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
            _call_loop(tanh_address, arguments.ctypes.data, dimensions.ctypes.data, steps.ctypes.data)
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
