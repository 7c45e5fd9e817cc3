"""DDS domains for the tools' own node graphs (tools/common/dds_domain.py): claims never repeat on one
host, their RTPS ports stay out of Linux's ephemeral range, and a user's ROS_DOMAIN_ID wins."""
from __future__ import annotations

import subprocess
import sys

from anyvisloc_ros.tools.common.dds_domain import claim_domain
from anyvisloc_ros.tools.evaluation import dds_eval

EPHEMERAL = range(32768, 61000)          # Linux's default net.ipv4.ip_local_port_range


def _rtps_ports(domain: int, participants: int = 120) -> set[int]:
    """The DDSI-RTPS 2.x default ports (section 9.6.1.1: PB 7400, DG 250, PG 2, d0..d3 = 0, 10, 1, 11)."""
    base = 7400 + 250 * domain
    return {base + 0, base + 1} | {base + off + 2 * p for p in range(participants) for off in (10, 11)}


def test_claims_differ_within_a_process_and_across_processes():
    mine = {claim_domain(), claim_domain()}
    assert len(mine) == 2
    other = subprocess.run([sys.executable, '-c', 'from anyvisloc_ros.tools.common.dds_domain import claim_domain; '
                                                  'print(claim_domain(), claim_domain())'],
                           capture_output=True, text=True, timeout=60, check=True).stdout.split()
    theirs = {int(d) for d in other}
    assert len(theirs) == 2 and not (theirs & mine), (mine, theirs)


def test_claimed_domains_keep_rtps_off_the_ephemeral_ports():
    for d in (claim_domain() for _ in range(3)):
        assert 0 < d <= 232
        clash = sorted(p for p in _rtps_ports(d) if p in EPHEMERAL)
        assert not clash, f"domain {d}: RTPS ports {clash[:3]}... are ephemeral"


def test_the_evaluation_keeps_a_user_domain_and_claims_one_otherwise(monkeypatch):
    monkeypatch.setenv('ROS_DOMAIN_ID', '42')
    assert dds_eval.ros_env()['ROS_DOMAIN_ID'] == '42'
    monkeypatch.delenv('ROS_DOMAIN_ID')
    got = int(dds_eval.ros_env()['ROS_DOMAIN_ID'])
    assert got not in {claim_domain() for _ in range(2)}
