"""`place_node`: SphereVLAD++ loop-closure detection as a ROS 2 node around the ROS-free pipeline.

Threads: the executor thread runs the subscription callback (checks + conversion, then a bounded intake queue),
the services and the diagnostics timer; one processing thread feeds the pipeline (KISS-ICP odometry, submaps);
the pipeline's worker thread (core/worker.py) encodes submaps and reports candidates, which are published from
that thread. A lock serialises the pipeline between the processing thread and the services. Nothing that a
message contains can raise out of a callback: bad input becomes a counted, rate-limited warning (see docs/node.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from spherevlad_ros.core.allocator import INFERENCE_HEAP_KEPT, retain_freed_memory
from spherevlad_ros.core.config import PipelineConfig
from spherevlad_ros.core.extrinsics import Extrinsics
from spherevlad_ros.core.pacing import Pacer
from spherevlad_ros.core.pipeline import PlaceRecognitionPipeline
from spherevlad_ros.core.ratelimit import WarningCounter
from spherevlad_ros.core.runner import ScanRunner
from spherevlad_ros.core.types import Scan, ScanResult
from spherevlad_ros.core.worker import ThreadedPipeline
from spherevlad_ros.errors import ConfigError, SphereVladError
from spherevlad_ros.io.pointcloud import cloud_header, message_to_scan
from spherevlad_ros.node import params
from spherevlad_ros.node.lifecycle import JobGate, ShutdownSignals, ros_argument_error

NODE_NAME = "place_node"


def _parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """Split our own options from ROS arguments (`--ros-args ...`), which go to rclpy untouched."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in args:
        i = args.index("--ros-args")
        own, ros = args[:i], args[i:]
    else:
        own, ros = args, []
    parser = argparse.ArgumentParser(
        prog=NODE_NAME,
        description="SphereVLAD++ LiDAR loop-closure node: subscribes to `points` (sensor_msgs/PointCloud2), "
        "publishes `lio_loop/loop_closure_detection` ([t_query, t_match]) and ~/loop_candidates, "
        "~/loop_constraint, ~/odometry, ~/submap_poses, ~/loop_markers, /diagnostics. Parameters and topics: "
        "docs/node.md and config/place_node.yaml.",
        epilog="Example: place_node --ros-args --params-file config/place_node.yaml --params-file config/hdl64.yaml "
        "-r points:=/velodyne_points. For large clouds across processes set FASTRTPS_DEFAULT_PROFILES_FILE to "
        "config/fastdds_shm.xml.",
    )
    parser.add_argument("--list-parameters", action="store_true", help="print every parameter and its default")
    parser.add_argument("ros_args", nargs="*", help=argparse.SUPPRESS)
    return parser.parse_args(own), ros


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry: parse, start ROS, spin until Ctrl-C / SIGTERM, shut down cleanly. Returns exit code."""
    try:
        options, ros_args = _parse_args(argv)
    except SystemExit as exc:  # --help / bad option: argparse already printed
        return int(exc.code or 0)
    if options.list_parameters:
        try:
            for spec in params.all_params():
                print(f"{spec.name} = {spec.default!r}  # {spec.description} {spec.constraints}".rstrip())
            sys.stdout.flush()
        except BrokenPipeError:  # `place_node --list-parameters | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0

    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.logging import LoggingSeverity, set_logger_level
    from rclpy.signals import SignalHandlerOptions

    # Our own SIGINT/SIGTERM handling (KeyboardInterrupt out of spin_once) keeps the ROS context valid while the
    # node closes, so the autosave and the last log lines still reach /rosout.
    set_logger_level("rcl", LoggingSeverity.FATAL)  # rcl's own line on bad arguments: ours below says it in one
    try:
        rclpy.init(args=[sys.argv[0], *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    except RuntimeError as exc:  # RCLError: unreadable params file, `-p` without a value
        print(f"[{NODE_NAME}] cannot start: invalid ROS arguments: {ros_argument_error(exc)}", file=sys.stderr)
        return 2
    finally:
        set_logger_level("rcl", LoggingSeverity.UNSET)
    signals = ShutdownSignals(NODE_NAME)  # also when started with SIGINT ignored
    retain_freed_memory(INFERENCE_HEAP_KEPT)
    node = None
    code = 0
    try:
        node = PlaceNode()
        # Services run beside the clouds and the diagnostics (their own callback group): a save or load never
        # holds up the cloud callback, and a call that finds a job running is answered "busy" at once.
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (SphereVladError, OSError, RuntimeError) as exc:  # bad parameter or model file: one clear line
        print(f"[{NODE_NAME}] cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 2
    finally:
        signals.shutting_down()  # later signals must not interrupt the autosave
        if node is not None:
            if not node.close() and code == 0:
                code = 1  # the autosave failed: a supervisor must notice
            node.destroy_node()
        rclpy.try_shutdown()
        signals.ignore()  # until the process is gone (interpreter finalisation would restore the default: a kill)
    return code


# The ROS part is imported lazily so `place_node --help` works without a ROS environment.
try:
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    from rclpy.node import Node as _NodeBase
except ImportError:  # pragma: no cover - rclpy is present wherever the node runs
    _NodeBase = object  # type: ignore[assignment,misc]


class PlaceNode(_NodeBase):  # type: ignore[misc,valid-type]
    """The loop-closure node. `pipeline_factory(config, on_candidate, on_submap, logger)` is for tests."""

    def __init__(
        self,
        node_name: str = NODE_NAME,
        *,
        pipeline_factory: Callable[..., Any] | None = None,
        **kwargs: Any,
    ):
        super().__init__(node_name, **kwargs)
        from spherevlad_ros.node import messages  # ROS message packages: only where the node runs

        self._messages = messages
        self._closed = False
        self._jobs = JobGate()
        self._values = self._declare_parameters()
        specs = {spec.name: spec for spec in params.all_params()}
        node_cfg = {k: v for k, v in self._values.items() if not specs[k].pipeline}
        self._cfg = node_cfg
        self._extrinsics = Extrinsics(node_cfg["frames.base_from_sensor"])
        if not self._extrinsics.identity and not node_cfg["frames.base"]:
            raise ConfigError("frames.base_from_sensor is set: name the base frame in frames.base (e.g. base_link)")
        pipeline_cfg = PipelineConfig.from_dict({k: v for k, v in self._values.items() if specs[k].pipeline})
        self._pipeline_config = pipeline_cfg
        self._log_effective_values()

        log = self.get_logger()
        self.warnings = WarningCounter(log.warning, period=node_cfg["warnings.period"])
        self.messages_in = 0
        self.candidates_published = 0
        self.callback_ms = 0.0
        self._poses_cache: list[tuple[int, float, Any]] = []
        self._loops: deque[tuple[Any, Any]] = deque(maxlen=max(1, node_cfg["markers.max_loops"]))
        self._last_diag_totals: tuple[int, int, int] = (0, 0, 0)

        self._create_publishers()
        self._loop_pacer = Pacer(node_cfg["lio_loop.min_interval"], self.pub_loop.publish)
        factory = pipeline_factory or _default_pipeline
        self.pipeline = factory(
            pipeline_cfg,
            on_candidate=self._on_candidate,
            on_submap=self._on_submap,
            logger=_python_logger(log, self.get_name(), node_cfg["warnings.period"]),
        )
        self.runner = ScanRunner(
            self.pipeline,
            pipeline_cfg.input,
            self.warnings.warn,
            self._on_result,
            worker=pipeline_cfg.worker,
            on_reset=self._forget_published,
        )
        self._lock = self.runner.lock
        if node_cfg["database.load_on_start"]:
            path = self.database_path()
            if path.exists():
                self.pipeline.load_database(str(path), localisation_only=pipeline_cfg.matching.localisation_only)
                log.info(f"loaded database {path} ({self.pipeline.stats().get('database_size', '?')} submaps)")
                self._publish_submap_poses()
            else:
                log.warning(f"database.load_on_start: {path} does not exist; starting with an empty database")

        self._create_services()
        self._subscription = self._create_subscription()
        self._diag_timer = self._create_diagnostics_timer(node_cfg["diagnostics.period"])
        if self._loop_pacer.interval > 0:
            from rclpy.clock import Clock, ClockType

            self._pacer_timer = self.create_timer(  # steady clock: paced on wall time, as LIO-SAM consumes
                min(0.1, self._loop_pacer.interval / 4),
                lambda: self._loop_pacer.poll(time.monotonic()),
                clock=Clock(clock_type=ClockType.STEADY_TIME),
            )
        log.info(
            f"ready: listening on {self._subscription.topic_name} "
            f"({'reliable' if pipeline_cfg.input.reliable else 'sensor-data'} QoS), "
            f"descriptor {self.pipeline.stats().get('backend', pipeline_cfg.descriptor.backend)}, "
            f"device {self.pipeline.stats().get('device', '?')}"
        )

    # ----------------------------------------------------------------------------------------------- parameters

    def _declare_parameters(self) -> dict[str, Any]:
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

        values: dict[str, Any] = {}
        for spec in params.all_params():
            descriptor = ParameterDescriptor(
                name=spec.name,
                description=spec.description,
                additional_constraints=spec.constraints,
                read_only=True,
            )
            if spec.low is not None and spec.high is not None:
                if isinstance(spec.default, int) and not isinstance(spec.default, bool):
                    descriptor.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
                elif isinstance(spec.default, float):
                    descriptor.floating_point_range = [
                        FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high), step=0.0)
                    ]
            try:
                value = self.declare_parameter(spec.name, spec.default, descriptor).value
            except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
                allowed = spec.constraints or spec.type_name
                raise ConfigError(f"parameter {spec.name!r}: {exc} (allowed: {allowed})") from exc
            problem = spec.problem(value)
            if problem:
                raise ConfigError(problem)
            values[spec.name] = list(value) if isinstance(spec.default, list) else value
        unknown = params.unknown_overrides(getattr(self, "_parameter_overrides", {}), values)
        if unknown:
            raise ConfigError(unknown)
        return values

    def _log_effective_values(self) -> None:
        lines = []
        for spec in params.all_params():
            value = self._values[spec.name]
            mark = "" if value == spec.default else "   (default " + repr(spec.default) + ")"
            lines.append(f"  {spec.name} = {value!r}{mark}")
        self.get_logger().info("effective parameters:\n" + "\n".join(lines))

    def database_path(self) -> Path:
        """database.path, or $ROS_HOME/spherevlad_database."""
        path = self._cfg["database.path"]
        if path:
            return Path(path).expanduser()
        return Path(os.environ.get("ROS_HOME", "~/.ros")).expanduser() / "spherevlad_database"

    # ----------------------------------------------------------------------------------------------- interfaces

    def _create_publishers(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Float64MultiArray, String
        from visualization_msgs.msg import MarkerArray

        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
        )
        self.pub_loop = self.create_publisher(Float64MultiArray, "lio_loop/loop_closure_detection", reliable)
        self.pub_candidates = self.create_publisher(String, "~/loop_candidates", reliable)
        self.pub_constraint = self.create_publisher(Odometry, "~/loop_constraint", reliable)
        self.pub_odometry = self.create_publisher(Odometry, "~/odometry", 10)
        self.pub_submaps = self.create_publisher(PoseArray, "~/submap_poses", latched)
        self.pub_markers = self.create_publisher(MarkerArray, "~/loop_markers", latched)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _create_services(self) -> None:
        from rclpy.callback_groups import ReentrantCallbackGroup
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import Trigger

        # KEEP_ALL: no request is dropped from the node's queue (the default depth 10 dropped calls of a storm);
        # reentrant: while one job runs, other calls are answered "busy" at once (see _answer).
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE
        )
        group = ReentrantCallbackGroup()
        for name, callback in (
            ("save_database", self._srv_save),
            ("load_database", self._srv_load),
            ("reset", self._srv_reset),
        ):
            self.create_service(Trigger, f"~/{name}", callback, qos_profile=qos, callback_group=group)

    def _create_diagnostics_timer(self, period: float) -> Any:
        """A steady-clock timer: with use_sim_time and no /clock, ROS time stands still, and so would a ROS timer."""
        from rclpy.clock import Clock, ClockType

        return self.create_timer(period, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _create_subscription(self) -> Any:
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2

        depth = self._pipeline_config.input.qos_depth
        if self._pipeline_config.input.reliable:
            qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        else:
            qos = QoSProfile(
                depth=depth,
                reliability=qos_profile_sensor_data.reliability,
                durability=qos_profile_sensor_data.durability,
                history=qos_profile_sensor_data.history,
            )
        return self.create_subscription(PointCloud2, "points", self._on_cloud, qos)

    # ----------------------------------------------------------------------------------------------- input path

    def _on_cloud(self, msg: Any) -> None:
        """Executor thread: the runner checks, converts and queues the cloud. Never raises."""
        start = time.perf_counter()
        self.messages_in += 1
        try:
            self.runner.submit(lambda: cloud_header(msg), lambda: message_to_scan(msg))
        except Exception as exc:  # the node never dies on input: a bug on odd data is a counted warning
            self.warnings.warn("internal_error", f"cloud callback failed: {type(exc).__name__}: {exc}")
        finally:
            self.callback_ms = (time.perf_counter() - start) * 1e3

    def _on_result(self, scan: Scan, result: ScanResult) -> None:
        """Processing thread: publish the odometry of a scan the pipeline used."""
        if result.pose is not None:
            child = self._cfg["frames.base"] or scan.frame_id or "base_link"
            stamp = scan.stamp if result.pose_stamp is None else result.pose_stamp  # when the pose holds
            pose = self._extrinsics.odometry(result.pose)
            self.pub_odometry.publish(self._messages.odometry_msg(stamp, pose, self._cfg["frames.odom"], child))

    # ----------------------------------------------------------------------------------------------- outputs

    def _on_candidate(self, candidate: Any) -> None:
        """Pipeline worker thread: an accepted, verified loop closure."""
        try:
            m = self._messages
            self._loop_pacer.offer(m.loop_closure_msg(candidate), time.monotonic())
            self.pub_candidates.publish(m.candidate_msg(candidate))
            self.pub_constraint.publish(m.constraint_msg(candidate, self._cfg["frames.submap_prefix"]))
            self.candidates_published += 1
            self._loops.append(
                (self._extrinsics.world(candidate.query_pose), self._extrinsics.world(candidate.match_pose))
            )
            self.get_logger().info(
                f"loop closure: submap {candidate.query_id} (t={candidate.query_stamp:.3f}) -> "
                f"{candidate.match_id} (t={candidate.match_stamp:.3f}), distance {candidate.descriptor_distance:.3f}, "
                f"fitness {candidate.fitness:.2f}, rmse {candidate.rmse:.2f} m"
            )
            self._publish_markers()
        except Exception as exc:  # runs on the pipeline's worker thread: a publishing bug must not stop it
            self.warnings.warn("internal_error", f"publishing a candidate failed: {type(exc).__name__}: {exc}")

    def _on_submap(self, submap: Any) -> None:
        try:
            self._poses_cache.append((int(submap.id), float(submap.stamp), self._extrinsics.world(submap.pose)))
            self.pub_submaps.publish(
                self._messages.submap_poses_msg(self._poses_cache, self._cfg["frames.odom"], float(submap.stamp))
            )
        except Exception as exc:  # runs on the pipeline's processing thread, which must keep going
            self.warnings.warn("internal_error", f"publishing submap poses failed: {type(exc).__name__}: {exc}")

    def _publish_submap_poses(self) -> None:
        self._poses_cache = [(int(i), float(s), self._extrinsics.world(p)) for i, s, p in self.pipeline.submap_poses()]
        self.pub_submaps.publish(
            self._messages.submap_poses_msg(self._poses_cache, self._cfg["frames.odom"], self.runner.last_stamp)
        )
        self._publish_markers()

    def _publish_markers(self) -> None:
        self.pub_markers.publish(
            self._messages.loop_markers_msg(list(self._poses_cache), list(self._loops), self._cfg["frames.odom"])
        )

    def stats(self) -> dict[str, Any]:
        """Node and pipeline counters (what /diagnostics carries)."""
        pipeline_stats = dict(self.pipeline.stats())
        warnings = self.warnings.counts()
        out: dict[str, Any] = {
            "messages_in": self.messages_in,
            **self.runner.stats(),
            "candidates_published": self.candidates_published,
            "callback_ms_last": self.callback_ms,
        }
        for key, value in pipeline_stats.items():
            if isinstance(value, dict):
                for sub, v in value.items():
                    out[f"pipeline.{key}.{sub}"] = v
            else:
                out[f"pipeline.{key}" if key in out or key.startswith("warnings") else key] = value
        for kind, count in sorted(warnings.items()):
            out[f"warnings.{kind}"] = count
        return out

    def _publish_diagnostics(self) -> None:
        try:
            from diagnostic_msgs.msg import DiagnosticStatus

            values = self.stats()
            totals = (self.warnings.total(), self.runner.queue.dropped, self.runner.guard.stamps.missing)
            level, message = DiagnosticStatus.OK, "ok"
            if not self.runner.is_alive() and not self._closed:
                level, message = DiagnosticStatus.ERROR, "processing thread stopped"
            elif totals != self._last_diag_totals:
                level, message = DiagnosticStatus.WARN, "bad input or drops since the last report (see values)"
            self._last_diag_totals = totals
            msg = self._messages.diagnostics_msg(
                f"{self.get_fully_qualified_name()}: loop closure",
                str(values.get("device", "")),
                int.from_bytes(level, "little") if isinstance(level, bytes) else int(level),
                message,
                values,
            )
            msg.header.stamp = self.get_clock().now().to_msg()
            self.pub_diagnostics.publish(msg)
        except Exception as exc:  # a timer callback that raises stops the executor, and with it the node
            self.warnings.warn("internal_error", f"diagnostics failed: {type(exc).__name__}: {exc}")

    # ----------------------------------------------------------------------------------------------- services

    def _answer(self, response: Any, action: str, work: Callable[[], str]) -> Any:
        """Fill a Trigger response from `work()` (its success message) or the exception it raised, and log it.

        One job at a time: a call that finds another one running is answered at once, `success: false, busy`.
        """
        if not self._jobs.try_enter(action):
            response.success = False
            response.message = f"busy: {self._jobs.running or 'another call'} is in progress; {action} not done"
            return response
        try:
            response.success, response.message = True, work()
            self.get_logger().info(response.message)
        except Exception as exc:  # a service answers every failure (not only DatabaseError/OSError) instead of dying
            response.success, response.message = False, f"{action} failed: {type(exc).__name__}: {exc}"
            self.get_logger().error(response.message)
        finally:
            self._jobs.leave()
        return response

    def _srv_save(self, request: Any, response: Any) -> Any:
        path = self.database_path()

        def work() -> str:
            with self._lock:
                self.pipeline.wait_idle(30.0)
                self.pipeline.save_database(str(path))
                size = self.pipeline.stats().get("database_size", "?")
            return f"saved {size} submaps to {path}"

        return self._answer(response, f"save to {path}", work)

    def _srv_load(self, request: Any, response: Any) -> Any:
        path = self.database_path()

        def work() -> str:
            with self._lock:
                self.pipeline.wait_idle(30.0)
                self.pipeline.load_database(
                    str(path), localisation_only=self._pipeline_config.matching.localisation_only
                )
                size = self.pipeline.stats().get("database_size", "?")
            self._loops.clear()
            self._publish_submap_poses()
            return f"loaded {size} submaps from {path}"

        return self._answer(response, f"load from {path}", work)

    def _forget_published(self) -> None:
        """After a reset: no loops to draw, no submap poses (republished empty)."""
        self._loops.clear()
        self._poses_cache = []
        self._publish_submap_poses()

    def _srv_reset(self, request: Any, response: Any) -> Any:
        def work() -> str:
            waiting = self.runner.reset()
            self._forget_published()
            return f"reset: database, odometry and {waiting} waiting clouds cleared"

        return self._answer(response, "reset", work)

    # ----------------------------------------------------------------------------------------------- shutdown

    def close(self) -> bool:
        """Stop the processing thread, finish encoding, autosave if asked, close the pipeline. Idempotent.

        Returns False when the autosave failed (main() then exits 1).
        """
        if self._closed:
            return True
        self._closed = True
        log = self.get_logger()
        self._jobs.close(60.0)  # a running save/load finishes first; later calls are answered busy
        runner = getattr(self, "runner", None)
        if runner is not None:
            runner.close()
        pipeline = getattr(self, "pipeline", None)
        if pipeline is None:
            return True
        ok = True
        try:
            pipeline.wait_idle(30.0)
            if self._cfg["database.autosave"]:
                path = self.database_path()
                pipeline.save_database(str(path))
                log.info(f"autosaved the database to {path}")
        except (SphereVladError, OSError) as exc:
            log.error(f"autosave failed: {type(exc).__name__}: {exc}")
            ok = False
        finally:
            pipeline.close()
        log.info(f"stopped after {self.messages_in} clouds, {self.candidates_published} loop closures")
        return ok


class _RosLogHandler(logging.Handler):
    """Forwards Python logging records (the pipeline's) to the node's ROS logger.

    Warnings and errors are rate-limited per message template (the pipeline counts them itself; under overload
    it would otherwise log one line per dropped submap).
    """

    def __init__(self, ros_logger: Any, period: float):
        super().__init__()
        self._ros = ros_logger
        self._warn = WarningCounter(ros_logger.warning, period=period)
        self._error = WarningCounter(ros_logger.error, period=period)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            key = f"pipeline: {str(record.msg)[:80]}"
            if record.levelno >= logging.ERROR:
                self._error.warn(key, text)
            elif record.levelno >= logging.WARNING:
                self._warn.warn(key, text)
            elif record.levelno >= logging.INFO:
                self._ros.info(text)
            else:
                self._ros.debug(text)
        except Exception:  # logging must never take the node down
            self.handleError(record)


def _python_logger(ros_logger: Any, name: str, period: float) -> logging.Logger:
    logger = logging.getLogger(f"spherevlad_ros.node.{name}")
    logger.handlers = [_RosLogHandler(ros_logger, period)]
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    return logger


def _default_pipeline(config: PipelineConfig, **kwargs: Any) -> ThreadedPipeline:
    return ThreadedPipeline(PlaceRecognitionPipeline(config, **kwargs))


if __name__ == "__main__":
    sys.exit(main())
