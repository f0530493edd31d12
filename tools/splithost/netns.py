"""Network namespaces and veth links standing in for the vehicle's hosts and the radio.

Three namespaces, joined by two veth pairs (addresses from private /24s made here, nowhere else):

    <prefix>-vis  10.77.1.2/24 --veth--  10.77.1.1/24  <prefix>-cmp  10.77.2.1/24 --veth--  10.77.2.2/24  <prefix>-gcs
    (vision host)        inter-host link           (compute host)         radio link          (ground station)

Each namespace has its own loopback (brought up), so the compute host's services talk to its
router over 127.0.0.1 as they do on the real host. Nothing is routed out of the namespaces:
there is no link to the root namespace and no default route.

All of it is plain `ip` (iproute2) commands; needs root (CAP_NET_ADMIN and a writable /run/netns).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

ROLES = ("vis", "cmp", "gcs")


class NetnsError(RuntimeError):
    """An `ip` command failed, or namespaces are not available on this machine."""


@dataclass(frozen=True)
class Link:
    """One veth pair: `a_if` in namespace `a`, `b_if` in namespace `b` (roles, see ROLES)."""

    name: str  # "inter" | "radio"
    a: str
    a_if: str
    a_addr: str  # CIDR
    b: str
    b_if: str
    b_addr: str

    def side(self, role: str) -> tuple[str, str]:
        """(interface, CIDR) of this link in the namespace of `role`."""
        if role == self.a:
            return self.a_if, self.a_addr
        if role == self.b:
            return self.b_if, self.b_addr
        raise KeyError(f"link {self.name} does not reach {role}")


@dataclass(frozen=True)
class Topology:
    """Names and addresses of the rig's namespaces. `prefix` makes the names unique (tests use
    `lars-t<pid>` so a person's `lars-*` rig and a test run never touch each other)."""

    prefix: str = "lars"
    subnet_base: str = "10.77"  # 10.77.1.0/24 inter-host, 10.77.2.0/24 radio
    links: tuple[Link, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not re.fullmatch(r"lars(-[a-z0-9]{1,12})?", self.prefix):
            raise ValueError(f"namespace prefix {self.prefix!r}: use 'lars' or 'lars-<1..12 of a-z0-9>'")
        if not re.fullmatch(r"10\.\d{1,3}", self.subnet_base) or not 0 <= int(self.subnet_base.split(".")[1]) <= 255:
            raise ValueError(f"subnet_base {self.subnet_base!r}: use '10.N' (private 10/8 only)")
        b = self.subnet_base
        links = (Link("inter", "vis", "veth-cmp", f"{b}.1.2/24", "cmp", "veth-vis", f"{b}.1.1/24"),
                 Link("radio", "gcs", "veth-cmp", f"{b}.2.2/24", "cmp", "veth-gcs", f"{b}.2.1/24"))
        object.__setattr__(self, "links", links)

    def ns(self, role: str) -> str:
        if role not in ROLES:
            raise KeyError(f"unknown host role {role!r}; choose from {ROLES}")
        return f"{self.prefix}-{role}"

    @property
    def namespaces(self) -> list[str]:
        return [self.ns(r) for r in ROLES]

    def link(self, name: str) -> Link:
        for ln in self.links:
            if ln.name == name:
                return ln
        raise KeyError(f"unknown link {name!r}; choose from {[ln.name for ln in self.links]}")

    def addr(self, link: str, role: str) -> str:
        """Bare IPv4 address of `role` on `link` (e.g. the router's 10.77.1.1 on 'inter')."""
        return self.link(link).side(role)[1].split("/")[0]


# ---- ip(8) ------------------------------------------------------------------------------------


def ip(*args: str, check: bool = True, timeout_s: float = 10.0) -> subprocess.CompletedProcess:
    """Run `ip ARGS...`; raises NetnsError with ip's message when it fails and `check`."""
    exe = shutil.which("ip") or "/usr/sbin/ip"
    try:
        r = subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout_s)
    except FileNotFoundError as e:
        raise NetnsError("the `ip` command (iproute2) is not installed") from e
    except subprocess.TimeoutExpired as e:
        raise NetnsError(f"ip {' '.join(args)}: no answer in {timeout_s} s") from e
    if check and r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or f'exit {r.returncode}'}")
    return r


def exec_argv(ns: str, argv: list[str]) -> list[str]:
    """The command line that runs `argv` inside namespace `ns` (ip execs it: same pid)."""
    return [shutil.which("ip") or "/usr/sbin/ip", "netns", "exec", ns, *argv]


def list_namespaces() -> list[str]:
    r = ip("netns", "list", check=False)
    return [line.split()[0] for line in r.stdout.splitlines() if line.strip()]


def pids_in(ns: str) -> list[int]:
    r = ip("netns", "pids", ns, check=False)
    return [int(x) for x in r.stdout.split() if x.isdigit()]


def available(prefix: str = "lars") -> tuple[bool, str]:
    """Can this process make namespaces? (ok, reason when not). Tries a real `ip netns add`."""
    if os.name != "posix" or not os.path.exists("/proc/self/ns/net"):
        return False, "no Linux network namespaces on this system"
    if os.geteuid() != 0:
        return False, "network namespaces need root (run as root or skip the split-host rig)"
    if shutil.which("ip") is None and not os.path.exists("/usr/sbin/ip"):
        return False, "the `ip` command (iproute2) is not installed"
    probe = f"{prefix}-probe{os.getpid() % 100000}"
    try:
        r = ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return False, f"`ip netns add` does not work here: {r.stderr.strip()}"
        r = ip("link", "add", "pa", "netns", probe, "type", "veth", "peer", "name", "pb", "netns", probe, check=False)
        if r.returncode != 0:
            return False, f"cannot make veth pairs here: {r.stderr.strip()}"
    except NetnsError as e:
        return False, str(e)
    finally:
        ip("netns", "del", probe, check=False)
    return True, ""


# ---- lifecycle --------------------------------------------------------------------------------


def kill_pids(pids: list[int], grace_s: float = 3.0) -> None:
    """SIGTERM, then SIGKILL what is left after `grace_s` (only these pids)."""
    for p in pids:
        try:
            os.kill(p, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    left = list(pids)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = [p for p in left if _exists(p)]
    for p in left:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie of ours counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] != "Z"
    except OSError:
        return False


def delete_namespace(ns: str) -> None:
    """Stop what still runs inside `ns` (processes a rig started there) and delete it."""
    pids = [p for p in pids_in(ns) if p != os.getpid()]
    if pids:
        log.info("stopping %d leftover process(es) in %s: %s", len(pids), ns, pids)
        kill_pids(pids)
    ip("netns", "del", ns, check=False)


def _owner_dead(ns: str) -> bool:
    """Test-run namespaces are named lars-t<pid>-<role>: stale when that pid is gone."""
    m = re.fullmatch(r"lars-t(\d+)-(?:vis|cmp|gcs)", ns)
    return m is not None and not _exists(int(m.group(1)))


def delete_stale(topo: Topology) -> list[str]:
    """Delete namespaces a crashed run left: this topology's own names, and those of test runs
    whose process is gone. A live rig of another prefix is left alone. Returns what was deleted."""
    mine = set(topo.namespaces)
    gone = []
    for ns in list_namespaces():
        if ns in mine or (ns.startswith("lars-") and _owner_dead(ns)):
            log.warning("deleting stale namespace %s", ns)
            delete_namespace(ns)
            gone.append(ns)
    return gone


def create(topo: Topology) -> None:
    """Make the namespaces, bring up lo in each, and join them with the veth links (up)."""
    try:
        for ns in topo.namespaces:
            ip("netns", "add", ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for ln in topo.links:
            a, b = topo.ns(ln.a), topo.ns(ln.b)
            # made directly inside the namespaces: no interface ever appears in the root namespace
            ip("link", "add", ln.a_if, "netns", a, "type", "veth", "peer", "name", ln.b_if, "netns", b)
            for ns, ifname, addr in ((a, ln.a_if, ln.a_addr), (b, ln.b_if, ln.b_addr)):
                ip("-n", ns, "addr", "add", addr, "dev", ifname)
                ip("-n", ns, "link", "set", ifname, "up")
    except NetnsError:
        destroy(topo)
        raise
    log.info("namespaces %s up (%s)", ", ".join(topo.namespaces),
             "; ".join(f"{ln.name}: {ln.a_addr} <-> {ln.b_addr}" for ln in topo.links))


def destroy(topo: Topology) -> None:
    for ns in topo.namespaces:
        if ns in list_namespaces():
            delete_namespace(ns)


def set_link(topo: Topology, link: str, role: str, up: bool) -> str:
    """`ip link set <veth> up|down` on `role`'s side of `link`; returns the interface name."""
    ifname, _ = topo.link(link).side(role)
    ip("-n", topo.ns(role), "link", "set", ifname, "up" if up else "down")
    log.info("%s: %s %s in %s", link, ifname, "up" if up else "down", topo.ns(role))
    return ifname


def link_state(topo: Topology, link: str, role: str) -> str:
    """'up', 'down' (set down here) or 'no-carrier' (up here, the peer's end is down)."""
    ifname, _ = topo.link(link).side(role)
    r = ip("-n", topo.ns(role), "-o", "link", "show", ifname)
    flags = r.stdout.split("<", 1)[1].split(">", 1)[0].split(",") if "<" in r.stdout else []
    if "UP" not in flags:
        return "down"
    return "up" if "LOWER_UP" in flags else "no-carrier"
