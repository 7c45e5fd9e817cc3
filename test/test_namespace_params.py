"""The shipped params files apply under a namespace (their roots are ``/**/<node>``).

Real node processes with ``--ros-args -r __ns:=/uav1 --params-file ...``: the bridge's non-default
value is read back over the parameter service (and garbage on its MAVLink port shows in its
diagnostics while it keeps running); the gallery and localizer are given their shipped
file with only ``map_path`` changed, and must fail on exactly that path (so the file was applied).
"""
from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from fc_helpers import free_udp_port
from rcl_interfaces.srv import GetParameters
from ros_helpers import ros_context, ros_env

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]


def _cmd(module: str, params: Path):
    return [sys.executable, '-m', f'anyvisloc_ros.nodes.{module}', '--ros-args', '-r', '__ns:=/uav1',
            '--params-file', str(params)]


@pytest.mark.parametrize('name', ['gallery', 'localizer'])
def test_shipped_yaml_applies_under_a_namespace(tmp_path, name):
    text = (ROOT / 'config' / f'{name}.yaml').read_text()
    assert f"\n/**/{name}:\n" in text
    marker = f'/nonexistent/{name}_uav1_map'
    params = tmp_path / f'{name}.yaml'
    params.write_text(text.replace("map_path: 'demo/scene'", f"map_path: '{marker}'"))
    r = subprocess.run(_cmd(f'{name}_node', params), env=ros_env(), cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert marker in r.stdout + r.stderr and "parameter 'map_path'" in r.stdout + r.stderr


def test_bridge_parameter_read_back_under_a_namespace(tmp_path):
    text = (ROOT / 'config' / 'gps_input.yaml').read_text()
    assert "\n/**/gps_input:\n" in text
    params = tmp_path / 'gps_input.yaml'
    port = free_udp_port()
    params.write_text(text.replace('satellites_visible: 10', 'satellites_visible: 17')
                      .replace("connection: 'udpout:127.0.0.1:14550'", f"connection: 'udpin:127.0.0.1:{port}'"))
    env = ros_env()
    proc = subprocess.Popen(_cmd('gps_input_node', params), env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        with ros_context(env) as ctx:
            node = rclpy.create_node('ns_param_reader', context=ctx)
            cli = node.create_client(GetParameters, '/uav1/gps_input/get_parameters')
            executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
            executor.add_node(node)
            deadline = time.monotonic() + 60
            while not cli.wait_for_service(timeout_sec=0.5):
                assert time.monotonic() < deadline and proc.poll() is None, "no /uav1/gps_input parameter service"
            fut = cli.call_async(GetParameters.Request(names=['satellites_visible', 'no_fix']))
            executor.spin_until_future_complete(fut, timeout_sec=20)
            values = fut.result().values
            assert values[0].integer_value == 17 and values[1].string_value == 'send'
            # Garbage on its MAVLink port: counted in /diagnostics, the node keeps running and waiting.
            diags = []
            node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.extend(m.status), 10)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for _ in range(5):
                    s.sendto(b'\xfd\x20not mavlink at all' * 8, ('127.0.0.1', port))
                    time.sleep(0.2)

            def link_status():
                for st in reversed(diags):
                    v = {kv.key: kv.value for kv in st.values}
                    if st.name == 'gps_input: MAVLink link' and int(v['bad_data']) >= 1:
                        return st, v
                return None
            deadline = time.monotonic() + 20
            while link_status() is None and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.2)
            st, v = link_status()
            assert st.level == DiagnosticStatus.WARN and v['state'] == 'waiting' and proc.poll() is None
            node.destroy_node()
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0]
    assert 'gps_input:' in out
