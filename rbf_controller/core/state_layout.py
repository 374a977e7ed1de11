"""The layout of the controller's `controller_state` message (std_msgs/Float64MultiArray).

One place for the names, shared by the controller that writes it and the readers (no ROS import):

    layout.dim[0]: label = comma-separated joint names, size = n joints, stride = n·F
    layout.dim[1]: label = comma-separated field names (`STATE_FIELDS`), size = F, stride = F
    data[data_offset + dim[1].stride·i + j] = field j of joint i

With B > 1 steps per message (the controller's `state_batch`) an outer dimension comes first:

    layout.dim[0]: label = `SAMPLE_DIMENSION`, size = B, stride = B·n·F
    layout.dim[1], dim[2]: the joints and fields as above
    data[data_offset + dim[1].stride·b + dim[2].stride·i + j]   (std_msgs/MultiArrayLayout's rule)

Readers look fields up by name, never by position, so fields can be added later.
"""

STATE_FIELDS = ("stamp", "reference", "reference_velocity", "position", "velocity", "error", "error_rate",
                "combined_error", "disturbance_estimate", "weight_norm", "torque", "pwm", "limit_guard")
STAMP_FIELD = STATE_FIELDS[0]
SAMPLE_DIMENSION = "sample"
MAX_SAMPLES_PER_MESSAGE = 1000  # bounds the controller's state_batch; readers refuse larger
