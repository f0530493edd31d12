"""Helpers of the secure-bus tests: the shipped secure Zenoh files rendered for loopback."""

from __future__ import annotations

import re
from pathlib import Path

import zenoh
from support.net import free_port

from services.runtime import ZenohSettings, open_session

SECURE = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "secure"


def render(name: str, tls_dir: Path, port: int, dest: Path, **replace: str) -> Path:
    """The shipped file with the cert directory, the router address and port rewritten."""
    text = (SECURE / name).read_text().replace("/etc/lars/tls/", f"{tls_dir}/")
    text = re.sub(r"tls/[A-Za-z0-9.\-]+:7447", f"tls/127.0.0.1:{port}", text)
    for old, new in replace.items():
        assert old in text, f"{name} has no {old!r}"
        text = text.replace(old, new)
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / name
    out.write_text(text)
    return out


class Net:
    """Sessions opened from the shipped files; with_router=False for a router run elsewhere on `port`."""

    def __init__(self, pki: Path, tmp: Path, port: int | None = None, with_router: bool = True) -> None:
        self.pki, self.tmp, self.port = pki, tmp, port or free_port()
        self.sessions: list[zenoh.Session] = []
        self.router = self.open("router.json5") if with_router else None

    def open(self, name: str, retry_s: float = 5.0, **replace: str) -> zenoh.Session:
        path = render(name, self.pki, self.port, self.tmp / "zenoh", **replace)
        s = open_session(ZenohSettings(config_file=str(path)), retry_s=retry_s)
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()
