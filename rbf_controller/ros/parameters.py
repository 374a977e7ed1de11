"""A node's parameters declared from one table, validated by its config's own function.

The idea of generate_parameter_library, in Python: each parameter is one `Param` row (ROS name,
default, description, checker and range, read-only, lower-only; `core.parameter_table`, beside
the config it fills); from the table the node gets its descriptors (`ros2 param describe` shows the range and the constraints), its start-up values
and its run-time checks. The validation is the config's own function (a frozen dataclass whose
construction checks every value), the same at start-up and in the on-set-parameters callback:

    from rbf_controller.core.validation import check_choice, check_real
    from rbf_controller.ros.parameters import ConfigParameters, Param

    REFERENCE_PARAMETERS = (
        Param("shape", "sine", "wave shape", check=check_choice, limits=dict(choices=SHAPES), read_only=True),
        Param("amplitude", 0.35, "[rad] half the peak-to-peak swing", check=check_real,
              limits=dict(low=0.0, low_open=True, high=10.0)),
        Param("period", 10.0, "[s] period of the wave", check=check_real, limits=dict(low=0.0, low_open=True)),
    )

    class ReferenceNode(Node):
        def __init__(self):
            super().__init__("reference")
            # declares, reads, builds ReferenceConfig(**values) (ConfigError: the node refuses to
            # start, naming parameter, value and range); a run-time change is refused with the
            # reason or, once it validated, handed to on_accept.
            self.parameters = ConfigParameters(self, REFERENCE_PARAMETERS, ReferenceConfig,
                                               on_accept=self._use)
            self.config = self.parameters.config

`config` is a dataclass type (built from the values by `Param.field`, and at run time by
`dataclasses.replace` of the latest accepted config), or any `build(values, base)` callable that
returns a validated config or raises `ConfigError` (e.g. `ControllerConfig.from_parameters`,
which re-broadcasts per-joint values). A node may hold several tables (the controller has one for
its control law, one for its own options): each callback looks at its own names only.

Ranges. A scalar of fixed type gets a ROS `FloatingPointRange` / `IntegerRange` (closed: an open
bound is in the text); a per-joint parameter (one value, or one per joint) is dynamically typed
and its range is in `additional_constraints` only. A real parameter is dynamically typed, so
`-p duration:=10` (an integer to ROS) is not refused for its missing decimal point. At start-up
the refusal is the project's own ("amplitude = -1 is out of range; allowed: (0, 10]"): a value
outside the ROS range is declared again without it and refused by the row's checker. At run time
rclpy checks the ROS range before any callback, so a fixed-type scalar out of its range is
refused in rclpy's words (which also name parameter, value and range); everything else is
refused by the config.

Defaults come from the rows, or from `defaults` (by ROS name; e.g. a shipped YAML file, as the
plant's plant.yaml); a row whose default is a `Parameter.Type` (e.g. STRING_ARRAY) is declared
without a value and read as None (a required parameter the node checks itself).

Lower-only parameters (`lower_only=True`, e.g. the controller's safety limits) accept a lower
value at run time, never a higher one: the start-up values bound whatever is changed later.
"""

from __future__ import annotations

import array
import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, \
    ParameterUninitializedException
from rclpy.parameter import Parameter

from rbf_controller.core.parameter_table import Param
from rbf_controller.core.validation import ConfigError, check_int, check_real

C = TypeVar("C")
INT64_MIN, INT64_MAX = -2**63, 2**63 - 1


def descriptor(param: Param, with_range: bool = True) -> ParameterDescriptor:
    """The ROS descriptor of `param`: its text, read-only flag, constraints and (for a scalar of
    fixed type, unless `with_range` is false) its ROS range."""
    descriptor = ParameterDescriptor(
        name=param.name, description=param.full_description(), read_only=param.read_only,
        dynamic_typing=param.per_joint or isinstance(param.default, float),
        additional_constraints=param.constraints_text())
    low, high = param.limits.get("low"), param.limits.get("high")
    if with_range and not param.per_joint and low is not None and high is not None:
        if param.check is check_real:
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
        elif param.check is check_int:
            descriptor.integer_range = [IntegerRange(from_value=max(int(low), INT64_MIN),
                                                     to_value=min(int(high), INT64_MAX), step=1)]
    return descriptor


def plain(value):
    """A parameter value as plain Python: arrays become lists."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    return value


def declare_parameters(node, params: Sequence[Param], defaults: Mapping | None = None) -> dict[str, Any]:
    """Declare `params` on `node`; their values (plain Python) by name.

    `defaults` (by ROS name) overrides the rows' defaults, e.g. values from a shipped YAML file.
    A value of the wrong type, or outside the ROS range, is refused by ConfigError naming the
    parameter (the config's own message where its checker refuses the value).
    """
    values = {}
    for param in params:
        default = param.default if defaults is None else defaults.get(param.name, param.default)
        try:
            try:
                declared = node.declare_parameter(param.name, default, descriptor(param))
            except InvalidParameterValueException:
                # Outside the ROS range: read it without the range and let the checker say why.
                declared = node.declare_parameter(param.name, default, descriptor(param, with_range=False))
                param.checked(plain(declared.value))
                raise
            values[param.name] = plain(declared.value)
        except ParameterUninitializedException:
            values[param.name] = None
        except (InvalidParameterTypeException, InvalidParameterValueException) as error:
            raise ConfigError(f"parameter {param.name}: {error}") from None
    return values


def dataclass_builder(config_type: type, params: Sequence[Param]) -> Callable[[dict, Any], Any]:
    """build(values, base) for a config dataclass: the values by field, over `base` if given."""
    attribute = {p.name: p.attribute for p in params}

    def build(values: dict, base=None):
        fields = {attribute[name]: value for name, value in values.items()}
        return config_type(**fields) if base is None else dataclasses.replace(base, **fields)
    return build


def refuse_raised(params: Sequence[Param], running, candidate, labels: Sequence[str] | None = None) -> None:
    """ConfigError when `candidate` raises a lower-only parameter of `running`.

    Per-entry values (tuples) are compared entry by entry; `labels` names the entries (the
    joints) in the message, else they are `name[i]`.
    """
    for param in params:
        if not param.lower_only:
            continue
        now, wanted = getattr(running, param.attribute), getattr(candidate, param.attribute)
        pairs = zip(now, wanted) if isinstance(now, tuple) else [(now, wanted)]
        for index, (limit, value) in enumerate(pairs):
            if value > limit:
                where = "" if not isinstance(now, tuple) else \
                    f" for {labels[index]}" if labels is not None else f" (entry {index})"
                raise ConfigError(f"{param.name} = {value:g}{where} would raise the running limit {limit:g}; "
                                  "a safety limit may only be lowered while running (restart to raise it)")


class ConfigParameters(Generic[C]):
    """A config held in a node's parameters: declared, read and validated at construction
    (ConfigError if a value is refused: the node does not start), then kept in step with
    run-time changes.

    `config` is the latest accepted configuration. A run-time change of parameters of this
    table is built over it with `build`; refused (with the reason, logged as a warning, `config`
    unchanged) when the build raises ConfigError or a lower-only parameter would rise; once it
    validated it becomes `config` and is handed to `on_accept(config)`, which may apply it at
    once or at a time of the node's choosing (`change_started` is when its callback began, on
    time.perf_counter). `labels(config)` names the entries of per-entry values in refusals (the
    controller's joints).
    """

    def __init__(self, node, params: Sequence[Param], config: type | Callable[[dict, Any], C], *,
                 defaults: Mapping | None = None, on_accept: Callable[[C], None] | None = None,
                 labels: Callable[[C], Sequence[str]] | None = None) -> None:
        self.params = tuple(params)
        self.names = frozenset(p.name for p in self.params)
        self._build = dataclass_builder(config, self.params) if isinstance(config, type) else config
        self._node, self._on_accept, self._labels = node, on_accept, labels
        self.change_started = 0.0  # time.perf_counter() [s] when the latest run-time change came in
        self.values = declare_parameters(node, self.params, defaults)
        self.config: C = self._build(dict(self.values), None)
        if not all(p.read_only for p in self.params):
            # After declaring: declaring calls the callbacks already registered, one per parameter.
            node.add_on_set_parameters_callback(self._on_set_parameters)

    def change(self, changes: dict) -> C:
        """The config with `changes` (by ROS name) applied over `config`; ConfigError if refused."""
        candidate = self._build(changes, self.config)
        refuse_raised(self.params, self.config, candidate, self._labels(self.config) if self._labels else None)
        return candidate

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        changes = {p.name: plain(p.value) for p in parameters if p.name in self.names}
        if not changes:
            return SetParametersResult(successful=True)
        self.change_started = time.perf_counter()  # an on_accept may time the whole callback from here
        try:
            candidate = self.change(changes)
        except ConfigError as error:
            self._node.get_logger().warning(f"refused parameter change: {error}")
            return SetParametersResult(successful=False, reason=str(error))
        self.config = candidate
        if self._on_accept is not None:
            self._on_accept(candidate)
        return SetParametersResult(successful=True)


__all__ = ["Param", "ConfigParameters", "declare_parameters", "descriptor", "dataclass_builder", "refuse_raised", "plain",
           "Parameter"]
