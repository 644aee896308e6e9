"""The jaxrace car node: ROS 2 glue over the numpy controller (`CarController` of the bundle).

    ros2 launch jaxrace_ros jaxrace.launch.py bundle_dir:=/path/to/bundle

Subscribes the scan (sensor-data QoS: best effort), the ego pose (``pose_topic``, type
``pose_type``; nav_msgs/Odometry of the particle filter by default) with the body twist of
``twist_topic`` (the pose message's own when empty), camera detections (``detections_topic``,
mapping in `jaxrace_ros.convert`) and, in simulation only, the true opponent odometry
(``opponent_topic``). Each scan runs one controller cycle and publishes its command as
ackermann_msgs/AckermannDriveStamped on ``drive_topic``; the deferred estimator then runs. A
timer at ``watchdog_rate`` publishes speed 0 while the scan or pose is missing or stale; on
shutdown a final zero-speed command goes out. All decisions are the controller's
(`jaxrace.car.controller`, tested without ROS); parameters: config/params.yaml, docs/car.md.

ROS is imported only inside `main` / `make_node`, so this module compiles and imports without it.
"""

from __future__ import annotations

import dataclasses
import os
import sys

from jaxrace_ros import convert

NODE_NAME = "jaxrace_node"

# node parameters (the controller's own come from ControllerConfig's fields and defaults)
NODE_PARAMETERS = {
    "bundle_dir": "",               # folder holding jaxrace_car/ and policy.npz
    "policy_file": "",              # default: <bundle_dir>/policy.npz
    "scan_topic": "/scan",
    "pose_topic": "/pf/pose/odom",
    "pose_type": "odometry",        # odometry | pose_stamped | pose_with_covariance
    "twist_topic": "/odom",         # body twist (nav_msgs/Odometry); "": the pose message's
    "detections_topic": "/opponent/detections",
    "detections_type": "point",     # point | detection2d | none
    "camera_fx": 0.0,               # detection2d only: focal length and principal point [px]
    "camera_cx": 0.0,
    "opponent_topic": "",           # simulation only: true opponent nav_msgs/Odometry
    "drive_topic": "/drive",
    "drive_frame": "base_link",
    "watchdog_rate": 50.0,          # Hz
}


def load_runtime(bundle_dir: str):
    """(runtime package, controller module): the ``jaxrace_car`` bundle in bundle_dir, else an
    importable ``jaxrace_car``, else ``jaxrace.car`` (a development checkout)."""
    import importlib

    if bundle_dir:
        if not os.path.isdir(os.path.join(bundle_dir, "jaxrace_car")):
            raise FileNotFoundError(f"no jaxrace_car bundle in {bundle_dir!r} (write one with "
                                    "jaxrace-export CHECKPOINT --bundle DIR)")
        sys.path.insert(0, os.path.abspath(bundle_dir))
    try:
        rt = importlib.import_module("jaxrace_car")
    except ImportError:
        rt = importlib.import_module("jaxrace.car")
    return rt, sys.modules[rt.CarController.__module__]


def controller_parameters(config_cls) -> dict:
    """The ControllerConfig fields as ROS parameter defaults (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(config_cls):
        v = f.default
        out[f.name] = [float(x) for x in v] if isinstance(v, tuple) else v
    return out


def make_node(rclpy_node_cls, msgs: dict, qos_sensor):
    """The node class over rclpy's Node (built here, so this module needs no ROS at import)."""

    class JaxraceNode(rclpy_node_cls):
        def __init__(self):
            super().__init__(NODE_NAME)
            self.declare_parameter("bundle_dir", NODE_PARAMETERS["bundle_dir"])
            rt, records = load_runtime(self.get_parameter("bundle_dir").value)
            self.records = records
            ctl_defaults = controller_parameters(rt.ControllerConfig)
            for name, default in {**NODE_PARAMETERS, **ctl_defaults}.items():
                if name != "bundle_dir":
                    self.declare_parameter(name, default)
            p = {n: self.get_parameter(n).value for n in {**NODE_PARAMETERS, **ctl_defaults}}
            self.settings = p
            policy_file = p["policy_file"] or os.path.join(p["bundle_dir"], "policy.npz")
            policy = rt.Policy.load(policy_file)
            cfg = rt.ControllerConfig.from_dict({k: p[k] for k in ctl_defaults})
            self.ctl = rt.CarController(policy, cfg, log=self.get_logger().warning)
            self.get_logger().info(
                f"policy {policy_file}: limits steer {policy.steer_max} rad, speed "
                f"[{policy.speed_min}, {policy.speed_max}] m/s; opponent {cfg.opponent}")
            self._twist = None
            self.drive_pub = self.create_publisher(msgs["AckermannDriveStamped"],
                                                   p["drive_topic"], 10)
            self.create_subscription(msgs["LaserScan"], p["scan_topic"], self._on_scan,
                                     qos_sensor)
            pose_cls = {"odometry": msgs["Odometry"], "pose_stamped": msgs["PoseStamped"],
                        "pose_with_covariance": msgs["PoseWithCovarianceStamped"]}
            if p["pose_type"] not in pose_cls:
                raise ValueError(f"pose_type must be one of {sorted(pose_cls)}")
            self.create_subscription(pose_cls[p["pose_type"]], p["pose_topic"], self._on_pose,
                                     qos_sensor)
            if p["twist_topic"]:
                self.create_subscription(msgs["Odometry"], p["twist_topic"], self._on_twist,
                                         qos_sensor)
            if p["detections_type"] == "point":
                self.create_subscription(msgs["PointStamped"], p["detections_topic"],
                                         self._on_point, qos_sensor)
            elif p["detections_type"] == "detection2d":
                from vision_msgs.msg import Detection2DArray

                self.create_subscription(Detection2DArray, p["detections_topic"],
                                         self._on_detection2d, qos_sensor)
            elif p["detections_type"] != "none":
                raise ValueError("detections_type must be point, detection2d or none")
            if p["opponent_topic"]:
                self.create_subscription(msgs["Odometry"], p["opponent_topic"],
                                         self._on_opponent, qos_sensor)
            self.create_timer(1.0 / float(p["watchdog_rate"]), self._on_timer)

        # ---------------------------------------------------------------- helpers
        def now(self) -> float:
            return self.get_clock().now().nanoseconds * 1e-9

        def publish(self, cmd) -> None:
            m = msgs["AckermannDriveStamped"]()
            m.header.stamp = self.get_clock().now().to_msg()
            m.header.frame_id = self.settings["drive_frame"]
            for k, v in convert.drive_fields(cmd).items():
                setattr(m.drive, k, v)
            self.drive_pub.publish(m)

        def _guard(self, what: str, fn, *a) -> None:
            try:
                fn(*a)
            except Exception as e:  # a message the node cannot read: stop, say why
                self.get_logger().error(f"{what}: {e!r}")
                self.publish(self.ctl.stop(self.now(), f"{what} failed: {e!r}"))

        # ---------------------------------------------------------------- callbacks
        def _on_scan(self, msg) -> None:
            def run():
                self.publish(self.ctl.on_scan(convert.scan_record(msg, self.records), self.now()))
                self.ctl.after_command()

            self._guard("scan", run)

        def _on_pose(self, msg) -> None:
            if self.settings["twist_topic"] and self._twist is None:
                return  # no twist yet: the pose watchdog keeps the car stopped
            self._guard("pose", lambda: self.ctl.on_pose(convert.pose_record(
                msg, self._twist if self.settings["twist_topic"] else None, self.records,
                self.settings["pose_type"])))

        def _on_twist(self, msg) -> None:
            self._twist = msg

        def _on_point(self, msg) -> None:
            self._guard("detection", lambda: self.ctl.on_detection(
                convert.point_detection(msg, self.records)))

        def _on_detection2d(self, msg) -> None:
            def run():
                for d in convert.detection2d_records(msg, self.records, float(self.settings["camera_fx"]),
                                                     float(self.settings["camera_cx"])):
                    self.ctl.on_detection(d)

            self._guard("detection", run)

        def _on_opponent(self, msg) -> None:
            self._guard("opponent", lambda: self.ctl.on_opponent(convert.pose_record(
                msg, None, self.records, "odometry")))

        def _on_timer(self) -> None:
            stop = self.ctl.watchdog(self.now())
            if stop is not None:
                self.publish(stop)

        def final_stop(self, repeats: int = 3) -> None:
            for _ in range(repeats):
                self.publish(self.ctl.shutdown(self.now()))

    return JaxraceNode


def main(args=None) -> int:
    import rclpy
    from ackermann_msgs.msg import AckermannDriveStamped
    from geometry_msgs.msg import PointStamped, PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan

    try:  # Humble+: keep the context alive on Ctrl-C so the final stop can be published
        from rclpy.signals import SignalHandlerOptions

        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except (ImportError, TypeError):
        rclpy.init(args=args)
    msgs = {"AckermannDriveStamped": AckermannDriveStamped, "LaserScan": LaserScan,
            "Odometry": Odometry, "PoseStamped": PoseStamped,
            "PoseWithCovarianceStamped": PoseWithCovarianceStamped,
            "PointStamped": PointStamped}
    node = make_node(Node, msgs, qos_profile_sensor_data)()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        if rclpy.ok():
            node.final_stop()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
