"""mocapbench doctor in network namespaces the test creates: a client with two interfaces
where only one faces the emulated NatNet server (Motive emulator streaming multicast), a
multicast route on the wrong one, a server behind a router, an nftables rule dropping the
data port; and an emulated A.R.T. DTrack controller pushing to the client (no hello to ask:
its sender is learned from its datagrams), with a rule dropping its port. Each case must name
its exact cause. Skipped without root, ip netns or nft."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

GROUP = "239.255.42.99"
SERVER, GOOD, OTHER, OTHER_GW = "10.77.1.1", "10.77.1.2", "10.77.2.2", "10.77.2.1"
ROUTED_SERVER = "10.77.9.1"  # on the server side of the other link, behind a gateway
DTRACK_PORT = 5071  # the emulated DTrack controller sends to GOOD on this port


def _require_privilege() -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (ip netns add)")
    for tool in ("ip", "nft"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (make install installs nftables)")


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=30)


@dataclass
class Lab:
    client: str
    server: str

    def doctor(
        self, *options: str, source: str = "natnet"
    ) -> tuple[int, dict[str, dict[str, object]]]:
        args = ["ip", "netns", "exec", self.client, sys.executable, "-m", "mocapbench.daemon.cli"]
        args += ["doctor", source, "--json", "--timeout", "1.5", "--stream-seconds", "1.5"]
        for option in options:
            args += ["-o", option]
        run = subprocess.run(args, capture_output=True, text=True, timeout=120)
        assert run.returncode in (0, 1), run.stderr
        report = json.loads(run.stdout)
        return run.returncode, {step["key"]: step for step in report["steps"]}


def _wait_for_command_port(server: str, emulator: subprocess.Popen[bytes]) -> None:
    """Until the emulator has bound its command port (it imports and plans its gait first)."""
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if emulator.poll() is not None:
            assert emulator.stderr is not None
            pytest.fail(f"the NatNet emulator ended: {emulator.stderr.read().decode()[-500:]}")
        bound = subprocess.run(
            ["ip", "netns", "exec", server, "cat", "/proc/net/udp"], capture_output=True, text=True
        ).stdout
        if ":05E6 " in bound:  # 1510, as /proc/net/udp writes ports
            time.sleep(1.0)  # and its first frames are out
            return
        time.sleep(0.2)
    pytest.fail("the NatNet emulator did not bind its command port within 60 s")


@pytest.fixture(scope="module")
def lab() -> Iterator[Lab]:
    _require_privilege()
    tag = uuid.uuid4().hex[:6]
    client, server = f"mbc-{tag}", f"mbs-{tag}"
    try:
        sh("ip", "netns", "add", client)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot create a network namespace: {exc.stderr.decode().strip()}")
    sh("ip", "netns", "add", server)
    emulator: subprocess.Popen[bytes] | None = None
    dtrack: subprocess.Popen[bytes] | None = None
    try:
        for name, peer in ((f"a{tag}", f"sa{tag}"), (f"b{tag}", f"sb{tag}")):
            sh(
                "ip",
                "link",
                "add",
                name,
                "netns",
                client,
                "type",
                "veth",
                "peer",
                peer,
                "netns",
                server,
            )
        inside = ["ip", "netns", "exec"]
        sh(*inside, client, "ip", "addr", "add", f"{GOOD}/24", "dev", f"a{tag}")
        sh(*inside, client, "ip", "addr", "add", f"{OTHER}/24", "dev", f"b{tag}")
        sh(*inside, server, "ip", "addr", "add", f"{SERVER}/24", "dev", f"sa{tag}")
        sh(*inside, server, "ip", "addr", "add", f"{OTHER_GW}/24", "dev", f"sb{tag}")
        sh(*inside, server, "ip", "addr", "add", f"{ROUTED_SERVER}/32", "dev", f"sb{tag}")
        for ns in (client, server):
            sh(*inside, ns, "ip", "link", "set", "lo", "up")
        for name in (f"a{tag}", f"b{tag}"):
            sh(*inside, client, "ip", "link", "set", name, "up")
        for name in (f"sa{tag}", f"sb{tag}"):
            sh(*inside, server, "ip", "link", "set", name, "up")
        sh(*inside, client, "ip", "route", "add", "10.77.9.0/24", "via", OTHER_GW)
        emulator = subprocess.Popen(
            [
                *inside,
                server,
                sys.executable,
                "-m",
                "mocapbench.daemon.cli",
                "emulate",
                "natnet",
                "--host",
                SERVER,
                "--multicast",
                GROUP,
                "--rate",
                "60",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        _wait_for_command_port(server, emulator)
        dtrack = subprocess.Popen(
            [
                *inside,
                server,
                sys.executable,
                "-m",
                "mocapbench.daemon.cli",
                "emulate",
                "dtrack",
                "--to",
                f"udp://{GOOD}:{DTRACK_PORT}",
                "--rate",
                "60",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        yield Lab(client, server)
    finally:
        for process in (emulator, dtrack):
            if process is not None:
                process.terminate()
                process.wait(timeout=10)
        for ns in (client, server):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def test_right_interface_everything_green(lab: Lab) -> None:
    status, steps = lab.doctor(f"server={SERVER}", f"local_address={GOOD}")
    assert status == 0, {k: v for k, v in steps.items() if v["ok"] is not True}
    assert steps["route"]["detail"].startswith("a")  # the interface that faces the server
    assert "multicast" in steps["hello"]["detail"]


def test_local_address_on_the_other_interface_is_named(lab: Lab) -> None:
    status, steps = lab.doctor(f"server={SERVER}", f"local_address={OTHER}")
    assert status == 1
    step = steps["local_address"]
    assert step["ok"] is False
    assert OTHER in step["detail"] and f"local_address={GOOD}" in step["fix"]


def test_multicast_route_on_the_wrong_interface_is_named(lab: Lab) -> None:
    tag = lab.client.split("-")[1]
    route = ["ip", "netns", "exec", lab.client, "ip", "route"]
    sh(*route, "add", f"{GROUP}/32", "dev", f"b{tag}")
    try:
        status, steps = lab.doctor(f"server={SERVER}", "local_address=0.0.0.0")
    finally:
        sh(*route, "del", f"{GROUP}/32", "dev", f"b{tag}")
    assert status == 1
    step = steps["multicast"]
    assert step["ok"] is False
    assert f"joined on b{tag}" in step["detail"] and "multicast route" in step["detail"]
    assert f"local_address={GOOD}" in step["fix"]


def test_server_behind_a_router_is_not_on_one_subnet(lab: Lab) -> None:
    status, steps = lab.doctor(f"server={ROUTED_SERVER}", f"local_address={OTHER}")
    assert status == 1
    step = steps["subnet"]
    assert step["ok"] is False and "10.77.2.0/24" in step["detail"]
    assert "router" in step["detail"]


def test_nftables_dropping_the_data_port_is_named(lab: Lab) -> None:
    nft = ["ip", "netns", "exec", lab.client, "nft"]
    table = "mocapbench_test"
    sh(*nft, "add", "table", "inet", table)
    sh(*nft, "add", "chain", "inet", table, "input", "{ type filter hook input priority 0 ; }")
    sh(*nft, "add", "rule", "inet", table, "input", "udp", "dport", "1511", "drop")
    try:
        status, steps = lab.doctor(f"server={SERVER}", f"local_address={GOOD}")
    finally:
        sh(*nft, "delete", "table", "inet", table)
    assert status == 1
    assert steps["hello"]["ok"] is True  # the command port still answers
    step = steps["datagrams"]
    assert step["ok"] is False
    assert "firewall" in step["fix"] and "udp dport 1511 drop" in step["fix"]


def _dtrack_doctor(lab: Lab) -> tuple[int, dict[str, dict[str, object]]]:
    """The DTrack emulator needs a few seconds to plan its walker before it sends."""
    deadline = time.monotonic() + 60.0
    while True:
        status, steps = lab.doctor(
            f"listen=udp://0.0.0.0:{DTRACK_PORT}", "rate_hz=60", source="dtrack"
        )
        if "no datagram" not in str(steps["hello"]["detail"]) or time.monotonic() > deadline:
            return status, steps
        time.sleep(1.0)


def test_a_dtrack_push_stream_is_green_with_its_sender_routed(lab: Lab) -> None:
    status, steps = _dtrack_doctor(lab)
    assert status == 0, {k: v for k, v in steps.items() if v["ok"] is not True}
    assert f"DTrack ASCII from {SERVER}" in str(steps["hello"]["detail"])
    assert SERVER in str(steps["route"]["detail"]) and steps["subnet"]["ok"] is True


def test_nftables_dropping_the_dtrack_port_is_named(lab: Lab) -> None:
    _dtrack_doctor(lab)  # the emulator sends
    nft = ["ip", "netns", "exec", lab.client, "nft"]
    table = "mocapbench_dtrack"
    sh(*nft, "add", "table", "inet", table)
    sh(*nft, "add", "chain", "inet", table, "input", "{ type filter hook input priority 0 ; }")
    sh(*nft, "add", "rule", "inet", table, "input", "udp", "dport", str(DTRACK_PORT), "drop")
    try:
        status, steps = lab.doctor(
            f"listen=udp://0.0.0.0:{DTRACK_PORT}", "rate_hz=60", source="dtrack"
        )
    finally:
        sh(*nft, "delete", "table", "inet", table)
    assert status == 1
    step = steps["hello"]
    assert step["ok"] is False and "no datagram" in str(step["detail"])
    assert f"udp dport {DTRACK_PORT} drop" in str(step["fix"]) and "firewall" in str(step["fix"])
