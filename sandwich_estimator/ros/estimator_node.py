"""``estimator_node``: the live estimator, thin glue over :class:`~sandwich_estimator.pipeline.EstimationPipeline`.

Each ``joint_states`` message is parsed for the node's joint (by name) and handed to
``EstimationPipeline.process(stamp_ns, u [V], velocity [m/s])``, the very code the offline
bag tools run; what it returns is published:

- ``~/state`` (JointState, ``name`` = the model's state names, ``position`` = x̂[k|k], the
  stamp of the input sample), ``~/covariance`` (Float64MultiArray, P[k|k] row-major, layout
  dims ``rows``, ``cols``), ``~/zone`` (UInt8: 1 up, 2 memory, 3 down; the conventional
  ``kf`` has no zone and publishes 0), ``~/backlash_output`` (Float64 v̂);
- ``~/zone_probabilities`` (Float64MultiArray: p(up), p(memory), p(down), layout dim
  ``zone`` of size 3), once per estimate, by the filters that compute them (``imm``, the
  default, and ``pf``);
- ``/diagnostics`` every ``diagnostics_period`` s: OK / WARN (samples skipped or rejected,
  gaps, outliers, inflations, restarts, or no sample during the period) / ERROR (filter
  re-initialised as unhealthy, or a callback failed) / STALE (no samples for
  ``stale_timeout`` s, or none yet), with counters (one ``skipped <reason>`` key per
  reason), mean NIS, the current zone and the receive → publish latency;
- ``~/reset`` (std_srvs/Trigger) re-initialises the filter.

Bad input (issue 5).  A sample the pipeline drops (zero, repeated or old stamp) publishes
nothing; one with a non-finite velocity or voltage still gives a predict-only estimate (a
bad voltage: the last good one held), counted as ``bad_velocity`` / ``bad_voltage``.  A
message without our joint, or without a velocity or effort entry at its index, is counted
by reason (``ignored other joints``, ``skipped no_velocity`` …) and never reaches the
pipeline.  Nothing non-finite is ever published: the pipeline re-initialises a filter
whose x̂, P or v̂ is not finite (``unhealthy``) before its result is used.

Hold policy.  Lost samples (a stamp step above ``gap_factor`` periods) become predict
steps with the last good input held (zero-order hold), at most ``max_fill`` of them; a
longer silence re-initialises the filter at the next sample.  Nothing is published while
no samples arrive (the estimate of a sample is published when the sample is there).

Staleness is judged on the node's clock (``get_clock()``: ROS time, i.e. sim time under
``use_sim_time``, as the diagnostics timer and every other ROS time-out), not on a
wall-clock of its own: a replay at any rate, or a test driving ``/clock``, sees the same
WARN / STALE sequence as a rig in real time.  The arrival time is read once per executor
callback (several samples), not per sample.

Time going back.  A backward jump of the node clock by more than ``backward_restart`` s
(``Clock.create_jump_callback``; under ``use_sim_time`` a bag played with ``--loop
--clock``, a simulation reset), or, without ``/clock``, three samples in a row stamped more
than ``backward_restart`` s before the last one and each later than the one before (a
restarted source), start a new timeline: the filter is re-initialised (counted in
``restarts``) and those samples are its first ones, so a looped bag gives the same
estimates in every loop.  A restart follows the data: samples that arrive before the
clock's jump is seen are held (at most three) and taken after it; after a clock jump the
first sample stamped that far back restarts at once, one that is not (the data's stamps
did not go back) ends the wait.  A single sample stamped far back (a corrupt stamp), or one
a few periods late, is an ``old_stamp`` and dropped.  ``backward_restart`` 0: never restart.
The rule is the pipeline's (:meth:`~sandwich_estimator.pipeline.EstimationPipeline.feed`),
so ``sandwich estimate`` on a looped bag restarts where the node does and gives the same
estimates; only the clock jump is the node's own.

Faults.  Every sample is handled inside ``try``: an exception (a bug, a fault injected by
a test monkeypatching ``pipeline.process``) is counted (``callback errors``, ERROR in
``/diagnostics``) and logged with its traceback at most every 5 s; the node carries on
with the next sample.  SIGINT and SIGTERM end it between two callbacks with exit code 0
(:func:`~sandwich_estimator.ros.run_node`).

Speed (issue 6).  rclpy's executor rebuilds its wait set over every entity of the node for
each callback, which costs more than the estimate itself, so one callback takes every
``joint_states`` message already waiting (up to :data:`DRAIN` more); the output messages
are built once and refilled (:class:`~.conversions.EstimateMessages`); the output
publishers carry no QoS event handlers; and the reliable history is ``qos_depth`` (1000)
deep, 0.5 s at 2 kHz.  With the ``mkf`` this keeps up with more than 2 k samples/s without
loss (``sandwich bench --only live``).
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from collections import Counter, deque
from collections.abc import Mapping
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import JumpHandle, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import (
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, UInt8
from std_srvs.srv import Trigger

from .. import topics
from ..errors import SandwichError
from ..pipeline import REJECT_REASONS, EstimationPipeline, Output
from . import conversions as conv
from . import run_node, shutdown_requested
from .params import (
    ESTIMATOR_PARAMETERS,
    EstimatorSettings,
    declare,
    estimator_settings,
    on_set_callback,
    unknown_overrides,
)

#: how many recent samples the latency figures in /diagnostics cover
LATENCY_WINDOW = 1000
#: joint_states messages taken per executor callback beyond the one it was called with
DRAIN = 64
#: reasons a joint_states message is skipped before the pipeline (it never sees them)
PARSE_SKIPS = (conv.NO_VELOCITY, conv.NO_EFFORT, conv.MALFORMED)
#: at most one traceback per this many seconds in the log
ERROR_THROTTLE_SEC = 5.0


class EstimatorNode(Node):
    """Subscribes ``joint_states``, runs the pipeline, publishes the estimate (see module doc)."""

    def __init__(self, node_name: str = topics.DEFAULT_ESTIMATOR, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self._values = declare(self, ESTIMATOR_PARAMETERS)
            self.settings: EstimatorSettings = estimator_settings(self._values)
        except SandwichError as err:
            name = self.get_name()
            self.destroy_node()
            raise type(err)(f'{name}: {err}') from err
        for name in unknown_overrides(self, ESTIMATOR_PARAMETERS):
            self.get_logger().warning(f'parameter {name!r} is not an estimator parameter; ignored')
        s = self.settings
        self.pipeline = EstimationPipeline(s.model, s.pipeline)
        self.filter = s.pipeline.filter
        self.state_names = s.model.state_names
        # counters the pipeline does not keep
        self.messages = 0                       # joint_states messages received
        self.published = 0                      # estimates published
        self.manual_resets = 0                  # ~/reset calls
        self.parse_skipped: Counter[str] = Counter()
        self.callback_errors = 0                # exceptions caught in callbacks
        self.clock_jumps = 0                    # backward jumps of the node clock
        self.last_zone: int | None = None
        self.last_stamp_ns: int | None = None
        self._node_clock = self.get_clock()
        self.last_arrival_ns: int | None = None  # node clock (ns) at the last sample's arrival
        self._batch_ns = 0                      # node clock at the start of this callback
        self.latency_ns: deque[int] = deque(maxlen=LATENCY_WINDOW)  # receive → ~/state sent
        self._t_state_ns = 0
        # time going back (see the module doc): the pipeline's rule, told of clock jumps
        back_ns = int(s.pipeline.backward_restart * 1e9)
        self._jump_handle: JumpHandle | None = None
        if back_ns > 0:
            self._jump_handle = self._node_clock.create_jump_callback(
                JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-back_ns),
                              on_clock_change=False),
                post_callback=self._on_time_jump)
        self._period_counts: dict[str, float] = self._counts()

        out_qos = QoSProfile(depth=s.qos_depth, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE)
        in_qos = qos_profile_sensor_data if s.qos == 'sensor_data' else out_qos
        # The output publishers go without rclpy's default QoS event handlers (incompatible
        # QoS / type warnings): each is one more entry in the wait set the executor rebuilds
        # for every sample (six publishers: ~0.3 ms per sample on a loaded 2-core machine).
        # A subscriber with an incompatible QoS still warns on its own side; the joint_states
        # subscription keeps them (a best-effort sensor publisher must be reported here).
        quiet = PublisherEventCallbacks(use_default_callbacks=False)

        def publisher(msg_type: Any, name: str, qos: QoSProfile | int) -> Publisher:
            return self.create_publisher(msg_type, name, qos, event_callbacks=quiet)

        self.pub_state = publisher(JointState, '~/' + topics.EST_STATE, out_qos)
        self.pub_cov = publisher(Float64MultiArray, '~/' + topics.EST_COVARIANCE, out_qos)
        self.pub_zone = publisher(UInt8, '~/' + topics.EST_ZONE, out_qos)
        self.pub_v = publisher(Float64, '~/' + topics.EST_BACKLASH, out_qos)
        # ~/zone_probabilities only for a filter that gives them (imm, pf)
        self.pub_probs = (publisher(Float64MultiArray, '~/' + topics.EST_ZONE_PROBABILITIES,
                                    out_qos)
                          if self.pipeline.has_probabilities else None)
        self._msgs = conv.EstimateMessages(self.state_names,
                                           zone_probabilities=self.pub_probs is not None)
        self.pub_diag = publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self.reset_service = self.create_service(Trigger, '~/' + topics.EST_RESET, self._on_reset)
        self.sub = self.create_subscription(JointState, topics.JOINT_STATES,
                                            self._on_joint_states, in_qos)
        self.diag_timer = self.create_timer(s.diagnostics_period, self.publish_diagnostics)
        self.add_on_set_parameters_callback(on_set_callback(
            ESTIMATOR_PARAMETERS, lambda: self._values,
            lambda values: estimator_settings(values, model=self.settings.model)))
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self.get_logger().info(
            f'{self.filter} estimator for joint {s.joint!r} of model {s.model.name} on '
            f'{self.sub.topic_name} ({s.qos}); publishing {self.pub_state.topic_name}')

    # ----------------------------------------------------------------- samples
    def _on_joint_states(self, msg: JointState) -> None:
        """One executor callback: this message, then up to ``DRAIN`` more already waiting.

        Taking the waiting messages here, straight from the subscription, spares each of
        them a round through the executor (a wait set rebuilt over every entity of the
        node), which costs more than the estimate itself; timers and services still run
        between callbacks.  A noted SIGINT/SIGTERM (:func:`~sandwich_estimator.ros.
        shutdown_requested`) ends the drain at once, so the node ends within one sample.
        Each sample is handled inside ``try`` (see the module doc, Faults).
        """
        self._batch_ns = self._node_clock.now().nanoseconds
        try:
            self._on_sample(msg)
        except Exception:               # noqa: BLE001 - counted and logged; the node goes on
            self._callback_failed('joint_states')
        sub = self.sub
        for _ in range(DRAIN):
            if shutdown_requested():    # SIGINT/SIGTERM: end within one sample
                return
            try:
                with sub.handle:
                    taken = sub.handle.take_message(JointState, False)
            except InvalidHandle:       # destroyed under us (shutdown)
                return
            if taken is None:
                return
            try:
                self._on_sample(taken[0])
            except Exception:           # noqa: BLE001 - counted and logged; the node goes on
                self._callback_failed('joint_states')

    def _callback_failed(self, what: str) -> None:
        """Count an exception caught in a callback; log it with its traceback (throttled)."""
        self.callback_errors += 1
        self.get_logger().error(
            f'{what} callback failed ({self.callback_errors} so far); carrying on:\n'
            f'{traceback.format_exc()}', throttle_duration_sec=ERROR_THROTTLE_SEC)

    def _on_sample(self, msg: JointState) -> None:
        t_in = time.perf_counter_ns()
        self.messages += 1
        sample = conv.parse_joint_state(msg, self.settings.joint)
        if isinstance(sample, str):
            self.parse_skipped[sample] += 1
            if sample != conv.OTHER_JOINT:      # other joints on a shared topic are normal
                self.get_logger().warning(
                    f'joint_states skipped ({sample}) for joint {self.settings.joint!r}',
                    throttle_duration_sec=5.0)
            return
        self.last_arrival_ns = self._batch_ns
        restarts = self.pipeline.restarts
        outs = self.pipeline.feed(sample.stamp_ns, sample.effort, sample.velocity,
                                  (t_in, sample.stamp_ns))
        if self.pipeline.restarts != restarts:
            self._note_restart()
        self._publish_all(outs)

    def _note_restart(self) -> None:
        p = self.pipeline
        self.get_logger().warning(
            f'time went back (stamp {p.last_stamp_ns} ns): filter re-initialised, '
            f'restart {p.restarts}', throttle_duration_sec=5.0)

    def _on_time_jump(self, jump: TimeJump) -> None:
        """The node clock jumped back (by more than ``backward_restart``): the pipeline
        restarts with the samples it holds, or with the first one stamped that far back."""
        try:
            self.clock_jumps += 1
            now = self._node_clock.now().nanoseconds
            if self.last_arrival_ns is not None:
                self.last_arrival_ns = now      # staleness counts from the new time
            self.get_logger().info(f'node clock jumped back by {-jump.delta.nanoseconds / 1e9:g} s')
            outs = self.pipeline.clock_went_back()
            if outs:
                self._note_restart()
                self._publish_all(outs)
        except Exception:               # noqa: BLE001 - a raising jump callback stops the others
            self._callback_failed('clock jump')

    def _publish_all(self, outs: list[tuple[Any, Output | None]]) -> None:
        """Publish what :meth:`EstimationPipeline.feed` gave (tag: receive time, stamp)."""
        for (t_in, stamp_ns), out in outs:
            if out is None:
                self.get_logger().warning(
                    f'sample at stamp {stamp_ns} ns dropped '
                    f'(skipped so far: {dict(self.pipeline.rejected)})', throttle_duration_sec=5.0)
                continue
            self.publish_output(out)
            self.latency_ns.append(self._t_state_ns - t_in)
            if out.rejected:
                self.get_logger().warning(
                    f'sample at stamp {out.stamp_ns} ns: {out.rejected}, predicted only',
                    throttle_duration_sec=5.0)

    def publish_output(self, out: Output) -> None:
        """Publish one pipeline output on ``~/state`` (first), covariance, zone, backlash
        and, for a filter that gives them, the zone probabilities."""
        r = out.result
        m = self._msgs
        pub_probs = self.pub_probs
        probs = None if pub_probs is None else out.probabilities
        if probs is not None and not np.isfinite(probs).all():
            probs = None                # never published non-finite (x̂, P, v̂: the pipeline)
        m.fill(out.stamp_ns, r.x, r.P, r.zone, r.v, probs)
        self.pub_state.publish(m.state)
        self._t_state_ns = time.perf_counter_ns()
        self.pub_cov.publish(m.covariance)
        self.pub_zone.publish(m.zone)
        self.pub_v.publish(m.backlash_output)
        if pub_probs is not None and probs is not None:
            pub_probs.publish(m.zone_probabilities)
        self.published += 1
        self.last_zone = int(r.zone)
        self.last_stamp_ns = out.stamp_ns

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.pipeline.reset()
        self.manual_resets += 1
        response.success = True
        response.message = (f'{self.filter} filter re-initialised (x̂ = x̂0, P = P0); '
                            'the next sample starts it afresh')
        self.get_logger().info(response.message)
        return response

    # ----------------------------------------------------------------- diagnostics
    def _counts(self) -> dict[str, float]:
        p = self.pipeline
        return {
            'skipped': p.skipped + sum(self.parse_skipped[r] for r in PARSE_SKIPS),
            'received': self.messages - sum(self.parse_skipped.values()),
            'gaps': p.gaps, 'lost': p.lost, 'resets': p.resets,
            'unhealthy': p.rejected.get('unhealthy', 0),
            'outliers': p.rejected.get('outlier', 0), 'inflations': p.inflations,
            'restarts': p.restarts, 'errors': self.callback_errors,
            'nis_sum': p.nis_sum, 'nis_count': p.nis_count,
        }

    def latency_ms(self, q: float) -> float:
        """Quantile ``q`` of the recent receive → ``~/state`` publish times, in ms."""
        if not self.latency_ns:
            return float('nan')
        return float(np.quantile(np.fromiter(self.latency_ns, dtype=float), q)) / 1e6

    def diagnostic_status(self) -> DiagnosticStatus:
        """The node's health now; the WARN/ERROR checks cover the time since the last call."""
        p = self.pipeline
        s = self.settings
        counts = self._counts()
        d = {k: counts[k] - self._period_counts[k] for k in counts}
        self._period_counts = counts
        joint = s.joint
        age = (math.nan if self.last_arrival_ns is None
               else max(0, self._node_clock.now().nanoseconds - self.last_arrival_ns) / 1e9)
        if self.last_arrival_ns is None:
            level, message = conv.LEVEL_STALE, f'no samples of joint {joint!r} yet'
        elif age > s.stale_timeout:
            level, message = conv.LEVEL_STALE, f'no samples of joint {joint!r} for {age:.1f} s'
        elif d['errors'] or d['unhealthy']:
            level = conv.LEVEL_ERROR
            parts = []
            if d['errors']:
                parts.append(f'{int(d["errors"])} callback error(s) (see the log)')
            if d['unhealthy']:
                parts.append(f'filter unhealthy, re-initialised {int(d["unhealthy"])} time(s)')
            message = ', '.join(parts)
        elif (d['skipped'] or d['gaps'] or d['resets'] or d['restarts'] or d['inflations']
              or not d['received']):
            level = conv.LEVEL_WARN
            parts = []
            if not d['received']:
                parts.append(f'no samples of joint {joint!r} for {age:.1f} s')
            if d['skipped']:
                outliers = f', {int(d["outliers"])} outlier(s)' if d['outliers'] else ''
                parts.append(f'{int(d["skipped"])} sample(s) skipped{outliers}')
            if d['gaps']:
                parts.append(f'{int(d["gaps"])} gap(s), {int(d["lost"])} lost sample(s)')
            if d['resets']:
                parts.append(f're-initialised {int(d["resets"])} time(s) after a silence')
            if d['restarts']:
                parts.append(f'time went back: restarted {int(d["restarts"])} time(s)')
            if d['inflations']:
                parts.append(f'P inflated {int(d["inflations"])} time(s) after outliers in a row')
            message = ', '.join(parts)
        else:
            level, message = conv.LEVEL_OK, f'{self.filter} estimating'
        period_nis = d['nis_sum'] / d['nis_count'] if d['nis_count'] else float('nan')
        values: dict[str, Any] = {
            'filter': self.filter,
            'model': s.model.name,
            'joint': joint,
            'messages': self.messages,
            'samples': p.samples,
            'estimates': self.published,
            'skipped': int(counts['skipped']),
        }
        for reason in (*REJECT_REASONS, *sorted(set(p.rejected) - set(REJECT_REASONS))):
            values[f'skipped {reason}'] = p.rejected.get(reason, 0)
        for reason in PARSE_SKIPS:
            values[f'skipped {reason}'] = self.parse_skipped[reason]
        values.update({
            'ignored other joints': self.parse_skipped[conv.OTHER_JOINT],
            'gaps': p.gaps,
            'lost': p.lost,
            'resets': p.resets,
            'manual resets': self.manual_resets,
            'restarts': p.restarts,
            'clock jumps back': self.clock_jumps,
            'held': p.held,
            'inflations': p.inflations,
            'callback errors': self.callback_errors,
            'last sample age (s)': age,
            'mean NIS': p.mean_nis,
            'mean NIS last period': period_nis,
            'zone': '-' if self.last_zone is None else self.last_zone,
            'last stamp (ns)': '-' if self.last_stamp_ns is None else self.last_stamp_ns,
            'latency p50 (ms)': self.latency_ms(0.5),
            'latency p99 (ms)': self.latency_ms(0.99),
        })
        return conv.diagnostic_status(f'{self.get_fully_qualified_name()}: state estimate',
                                      level, message, joint, values)

    def publish_diagnostics(self) -> None:
        try:
            status = self.diagnostic_status()
            self.pub_diag.publish(conv.diagnostic_array(self._node_clock.now().nanoseconds, [status]))
        except Exception:               # noqa: BLE001 - counted and logged; the node goes on
            self._callback_failed('diagnostics')

    # ----------------------------------------------------------------- parameters
    def _on_parameters_set(self, params: list[Parameter]) -> None:
        values: Mapping[str, Any] = {**self._values, **{
            p.name: p.value for p in params if p.name in self._values}}
        if values == self._values:
            return
        old = self.settings
        self._values = dict(values)
        self.settings = estimator_settings(self._values, model=old.model)
        self.pipeline.config = self.settings.pipeline   # gap_factor, max_fill; filter is read-only
        if self.settings.diagnostics_period != old.diagnostics_period:
            self.destroy_timer(self.diag_timer)
            self.diag_timer = self.create_timer(self.settings.diagnostics_period,
                                                self.publish_diagnostics)


def main(args: list[str] | None = None) -> int:
    """Spin one :class:`EstimatorNode` until SIGINT or SIGTERM; the exit code (see :func:`run_node`)."""
    return run_node(EstimatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
