"""``simulator_node``: the sandwich plant stepped at its sample time, publishing DESIGN §5 topics.

Every sample k it takes the drive voltage u_k (the model's excitation, ``square_sine``,
``sine``, or the latest ``drive_voltage``), calls :meth:`sandwich_estimator.plant.Plant.step`
and publishes

- ``joint_states``: ``name=[joint]``, ``velocity=[y_k / velocity_scale]`` (m/s, with the
  measurement noise), ``effort=[u_k]`` (V), ``header.stamp`` = the sample time
  t0 + k·T (t0: the node clock at the first sample; T: the model's sample time);
- ``truth/state`` (JointState, position = x_k), ``truth/zone`` (UInt8 i_k),
  ``truth/backlash_output`` (Float64 v_k).

A timer on the node's clock calls :meth:`SimulatorNode.publish_sample` every T / speed_factor
seconds, so ``use_sim_time`` is honoured (the samples follow ``/clock``); tests may stop the
timer and call :meth:`~SimulatorNode.publish_sample` themselves.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Any

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.timer import Timer
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, UInt8

from .. import topics
from ..errors import SandwichError
from ..model import excitation_sample
from ..plant import Plant
from . import conversions as conv
from . import run_node
from .params import (
    SIMULATOR_PARAMETERS,
    SimulatorSettings,
    declare,
    on_set_callback,
    simulator_settings,
    unknown_overrides,
)

#: history depth of everything the simulator publishes (reliable)
PUBLISH_DEPTH = 100


class SimulatorNode(Node):
    """Steps a :class:`~sandwich_estimator.plant.Plant`; one :meth:`publish_sample` per sample."""

    def __init__(self, node_name: str = topics.DEFAULT_SIMULATOR, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self._values = declare(self, SIMULATOR_PARAMETERS)
            self.settings: SimulatorSettings = simulator_settings(self._values)
            s = self.settings
            self.plant = Plant(s.model, Q=s.Q, R=s.R, seed=s.seed)
        except SandwichError as err:
            name = self.get_name()
            self.destroy_node()
            raise type(err)(f'{name}: {err}') from err
        for name in unknown_overrides(self, SIMULATOR_PARAMETERS):
            self.get_logger().warning(f'parameter {name!r} is not a simulator parameter; ignored')
        model = self.settings.model
        self.period_ns = round(model.sample_time * 1e9)
        self.t0_ns: int | None = None
        self.drive_voltage = 0.0
        qos = QoSProfile(depth=PUBLISH_DEPTH, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.pub_joint = self.create_publisher(JointState, topics.JOINT_STATES, qos)
        self.pub_state = self.create_publisher(JointState, topics.TRUTH_STATE, qos)
        self.pub_zone = self.create_publisher(UInt8, topics.TRUTH_ZONE, qos)
        self.pub_v = self.create_publisher(Float64, topics.TRUTH_BACKLASH, qos)
        if self.settings.excitation == 'topic':
            self.create_subscription(Float64, topics.DRIVE_VOLTAGE, self._on_drive, qos)
        self.add_on_set_parameters_callback(on_set_callback(
            SIMULATOR_PARAMETERS, lambda: self._values,
            lambda values: simulator_settings(values, model=self.settings.model)))
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self.timer: Timer | None = None
        self.start()
        s = self.settings
        self.get_logger().info(
            f'simulating {model.name} (T = {model.sample_time * 1e3:g} ms, excitation '
            f'{s.excitation}, seed {s.seed}, speed x{s.speed_factor:g}) on '
            f'{self.resolve_topic_name(topics.JOINT_STATES)}, joint {s.joint!r}')

    # ----------------------------------------------------------------- timer control
    @property
    def running(self) -> bool:
        return self.timer is not None

    def start(self) -> None:
        """(Re)create the sample timer at T / speed_factor on the node clock."""
        self.stop()
        self.timer = self.create_timer(self.settings.timer_period, self._on_timer)

    def stop(self) -> None:
        """Stop the timer; samples then come only from :meth:`publish_sample`."""
        if self.timer is not None:
            self.destroy_timer(self.timer)
            self.timer = None

    def _on_timer(self) -> None:
        self.publish_sample()

    # ----------------------------------------------------------------- one sample
    def publish_sample(self) -> int | None:
        """Step the plant once and publish sample k; its stamp in ns, or None if not yet.

        Not yet: the node clock reads 0 (``use_sim_time`` before any ``/clock``), or, before
        the first sample, fewer than ``wait_for_subscribers`` subscribers on ``joint_states``
        or fewer than ``wait_for_truth_subscribers`` on one of the ``truth/*`` topics.
        """
        s = self.settings
        if self.t0_ns is None:
            now = self.get_clock().now().nanoseconds
            if now <= 0:
                self.get_logger().info('waiting for /clock', throttle_duration_sec=5.0)
                return None
            if self.pub_joint.get_subscription_count() < s.wait_for_subscribers:
                self.get_logger().info(
                    f'waiting for {s.wait_for_subscribers} joint_states subscribers',
                    throttle_duration_sec=5.0)
                return None
            if any(p.get_subscription_count() < s.wait_for_truth_subscribers
                   for p in (self.pub_state, self.pub_zone, self.pub_v)):
                self.get_logger().info(
                    f'waiting for {s.wait_for_truth_subscribers} subscribers on each truth topic',
                    throttle_duration_sec=5.0)
                return None
            self.t0_ns = now
        k = self.plant.k
        u = self.drive_voltage if s.excitation == 'topic' else excitation_sample(s.excitation, k)
        y, x, zone, v, _o = self.plant.step(u)
        stamp_ns = self.t0_ns + k * self.period_ns
        model = s.model
        self.pub_joint.publish(conv.joint_sample_msg(stamp_ns, s.joint, u, y / model.velocity_scale))
        self.pub_state.publish(conv.state_msg(stamp_ns, model.state_names, x))
        self.pub_zone.publish(conv.zone_msg(zone))
        self.pub_v.publish(conv.float_msg(v))
        return stamp_ns

    def _on_drive(self, msg: Float64) -> None:
        value = float(msg.data)
        if math.isfinite(value):
            self.drive_voltage = value
        else:
            self.get_logger().warning(f'drive_voltage {value!r} ignored: not finite',
                                      throttle_duration_sec=5.0)

    # ----------------------------------------------------------------- parameters
    def _on_parameters_set(self, params: list[Parameter]) -> None:
        values: Mapping[str, Any] = {**self._values, **{
            p.name: p.value for p in params if p.name in self._values}}
        if values == self._values:
            return
        old = self.settings
        self._values = dict(values)
        self.settings = simulator_settings(self._values, model=old.model)
        if self.running and self.settings.timer_period != old.timer_period:
            self.start()


def main(args: list[str] | None = None) -> int:
    """Spin one :class:`SimulatorNode` until SIGINT or SIGTERM; the exit code (see :func:`run_node`)."""
    return run_node(SimulatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
