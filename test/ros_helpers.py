"""Shared by the tests that run real nodes over DDS (not a test module): the environment of a
test's own DDS domain, an rclpy context on it, a node as a process with its log, the in-process
player node, and waiting for a condition with the nodes' logs on a timeout."""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Imu
from std_msgs.msg import Header

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.tools.common.dds_domain import claim_domain

__all__ = ['BIN', 'NodeProc', 'Player', 'keep_logs', 'node_command', 'ros_context', 'ros_env', 'wait_for']

BIN = Path(sys.executable).parent
#: What this process must share with the node processes to discover them.
_DDS_KEYS = ('ROS_DOMAIN_ID', 'ROS_LOCALHOST_ONLY', 'ROS_AUTOMATIC_DISCOVERY_RANGE')


def ros_env() -> dict:
    """This environment for node processes on a DDS domain of their own (claimed for this test
    process, docs/design.md, Replay and evaluation), discovering over loopback only, logging
    unbuffered."""
    env = dict(os.environ)
    env.pop('ROS_LOCALHOST_ONLY', None)   # deprecated in Jazzy; it would override the discovery range
    env.update({'ROS_DOMAIN_ID': str(claim_domain()), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                'PYTHONUNBUFFERED': '1', 'RCUTILS_LOGGING_BUFFERED_STREAM': '0'})
    return env


@contextlib.contextmanager
def ros_context(env: dict):
    """An initialized rclpy context of this process on the DDS domain of ``env``; shut down and
    ``os.environ`` put back on exit."""
    saved = {k: os.environ.get(k) for k in _DDS_KEYS}
    for k in _DDS_KEYS:
        if k in env:
            os.environ[k] = env[k]
        else:
            os.environ.pop(k, None)
    try:
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        try:
            yield ctx
        finally:
            rclpy.shutdown(context=ctx)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def keep_logs(tmp: Path):
    """Copy a module's node logs (and what else it wrote) to ``$ANYVISLOC_KEEP_DDS_LOGS`` where set,
    for looking at a failure after the temporary folder is gone."""
    if os.environ.get('ANYVISLOC_KEEP_DDS_LOGS'):
        shutil.copytree(tmp, os.environ['ANYVISLOC_KEEP_DDS_LOGS'], dirs_exist_ok=True)


def node_command(exe: str) -> list[str]:
    """How to start node ``exe`` ('gallery', 'localizer'): its console script where the package is
    installed, else ``python -m``."""
    return [str(BIN / exe)] if (BIN / exe).exists() else [sys.executable, '-m', f'anyvisloc_ros.nodes.{exe}_node']


class NodeProc:
    """A node as a real process (``launcher --ros-args --params-file params ...``), its output in
    ``<workdir>/<name>.log``."""

    def __init__(self, name: str, launcher: list[str], params: Path, env: dict, workdir: Path, ros_args=()):
        self.name = name
        self.log_path = workdir / f"{name}.log"
        self._log = open(self.log_path, 'w')
        self.p = subprocess.Popen([*launcher, '--ros-args', '--params-file', str(params), *ros_args],
                                  env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=str(workdir))

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors='replace')

    def stop(self):
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._log.close()


def wait_for(pred, timeout: float, what: str, procs=(), lock=None):
    """The first true value of ``pred()`` (called under ``lock`` where given), polled every 50 ms;
    after ``timeout`` s an AssertionError with the end of each process's log."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with lock or contextlib.nullcontext():
            v = pred()
        if v:
            return v
        time.sleep(0.05)
    logs = '\n'.join(f"----- {p.name} -----\n{p.log()[-4000:]}" for p in procs)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{logs}")


class Player:
    """The in-process test node, spun on a thread: publishers of the sensor topics of a camera;
    a test module's subclass adds the collectors of what the nodes say (under ``lock``)."""

    def __init__(self, ctx, name: str, camera):
        self.node = n = rclpy.create_node(name, context=ctx)
        self.camera = camera
        sd = qos_profile_sensor_data
        self.pub_img = n.create_publisher(CompressedImage, itf.TOPIC_IMAGE_COMPRESSED, sd)
        self.pub_info = n.create_publisher(CameraInfo, itf.TOPIC_CAMERA_INFO, sd)
        self.pub_imu = n.create_publisher(Imu, itf.TOPIC_IMU, sd)
        self.pub_alt = n.create_publisher(PointStamped, itf.TOPIC_ALTITUDE, sd)
        self.lock = threading.Lock()
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def collect(self, lst: list, m):
        with self.lock:
            lst.append(m)

    def send(self, t: float, image_msg=None, R_imu=None, alt=None, camera_info=True, imu_msgs=None):
        """One frame at ``t``: CameraInfo, Imu and altitude 10 ms either side (or ``imu_msgs``
        stamped ``t``), then, once those have had time to arrive, the image."""
        stamp = messages.stamp(t)
        if camera_info:
            self.pub_info.publish(messages.camera_info(self.camera, stamp, itf.FRAME_CAMERA))
        for dt in (-0.01, 0.01):
            st = messages.stamp(t + dt)
            if imu_msgs is None and R_imu is not None:
                self.pub_imu.publish(messages.imu(R_imu, st, itf.FRAME_BASE))
            if alt is not None:
                p = PointStamped(header=Header(stamp=st, frame_id=itf.FRAME_MAP))
                p.point.z = float(alt)
                self.pub_alt.publish(p)
        for m in imu_msgs or ():
            m.header = Header(stamp=stamp, frame_id=itf.FRAME_BASE)
            self.pub_imu.publish(m)
        time.sleep(0.1)
        if image_msg is not None:
            image_msg.header = Header(stamp=stamp, frame_id=itf.FRAME_CAMERA)
            self.pub_img.publish(image_msg)

    def wait(self, pred, timeout: float, what: str, procs=()):
        return wait_for(pred, timeout, what, procs, lock=self.lock)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
