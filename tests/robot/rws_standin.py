"""A local stand-in for the YuMi controller's RWS: the endpoints abb_robot_client calls.

An ``http.server`` on 127.0.0.1 in a thread, speaking what ``abb_robot_client.rws.RWS``
expects: HTTP digest authentication (a 401 challenge, then every request checked against
the user and password), ``?json=1`` on every URL, JSON bodies with ``_embedded._state``,
``Content-Type: application/json`` exactly, 204 for actions, and RWS's error body
(``_embedded.status.code/msg``) with status 400 for a refused action.

The state is a few fields that the tests set; the POST actions change it as a controller
would (motors on only in AUTO unless the test says the motors refuse; RAPID starts only with
the motors on). ``requests`` records every authenticated request as (method, path, form).
"""

from __future__ import annotations

import hashlib
import json
import threading
import urllib.parse
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

REALM = "validusers@robapi.abb"
NONCE = "5f1d2e3c4b5a69788796a5b4c3d2e1f0"


def _md5(text: str) -> str:
    return hashlib.md5(text.encode()).hexdigest()


@dataclass
class Controller:
    """What the stand-in controller reports; tests set these before the calls."""

    opmode: str = "AUTO"
    ctrlstate: str = "motoroff"
    execstate: str = "stopped"
    tasks: tuple[str, ...] = ("T_ROB_L", "T_ROB_R")
    motors_refuse: bool = False  # motors on is accepted but the state stays (a safety stop)
    elog: list[dict[str, Any]] = field(default_factory=list)
    username: str = "Default User"
    password: str = "robotics"
    requests: list[tuple[str, str, dict[str, str]]] = field(default_factory=list)
    challenges: int = 0


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:  # keep test output quiet
        pass

    def _authorized(self) -> bool:
        header = self.headers.get("Authorization", "")
        if not header.startswith("Digest "):
            return False
        fields = dict(
            (k.strip(), v.strip().strip('"'))
            for k, v in (p.split("=", 1) for p in header[7:].split(",") if "=" in p)
        )
        c = self.server.controller
        ha1 = _md5(f"{c.username}:{REALM}:{c.password}")
        ha2 = _md5(f"{self.command}:{fields.get('uri', '')}")
        expected = _md5(
            f"{ha1}:{NONCE}:{fields.get('nc')}:{fields.get('cnonce')}:{fields.get('qop')}:{ha2}"
        )
        return fields.get("username") == c.username and fields.get("response") == expected

    def _reply(self, status: int, body: Any = None) -> None:
        data = b"" if body is None else json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def _state(self, *items: dict[str, Any]) -> None:
        self._reply(200, {"_embedded": {"_state": list(items)}})

    def _error(self, msg: str) -> None:
        self._reply(400, {"_embedded": {"status": {"code": -1073445865, "msg": msg}}})

    def _handle(self) -> None:
        length = int(self.headers.get("Content-Length", 0) or 0)
        body = self.rfile.read(length).decode() if length else ""
        if not self._authorized():
            self.server.controller.challenges += 1
            self.send_response(401)
            self.send_header(
                "WWW-Authenticate", f'Digest realm="{REALM}", nonce="{NONCE}", qop="auth"'
            )
            page = b"<html><body>401 Unauthorized</body></html>"
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)
            return
        form = dict(urllib.parse.parse_qsl(body))
        c = self.server.controller
        c.requests.append((self.command, self.path, form))
        url = urllib.parse.urlsplit(self.path)
        query = dict(urllib.parse.parse_qsl(url.query))
        action = query.get("action")
        if self.command == "GET":
            self._get(url.path)
        else:
            self._post(url.path, action, form)

    def _get(self, path: str) -> None:
        c = self.server.controller
        if path == "/rw/panel/ctrlstate":
            self._state({"ctrlstate": c.ctrlstate})
        elif path == "/rw/panel/opmode":
            self._state({"opmode": c.opmode})
        elif path == "/rw/rapid/execution":
            self._state({"ctrlexecstate": c.execstate, "cycle": "once"})
        elif path == "/rw/rapid/tasks":
            self._state(
                *(
                    {
                        "name": t,
                        "type": "norm",
                        "taskstate": "linked",
                        "excstate": "started" if c.execstate == "running" else "ready",
                        "active": "On",
                        "motiontask": "TRUE",
                    }
                    for t in c.tasks
                )
            )
        elif path == "/rw/elog/0/":
            self._state(*c.elog)
        else:
            self._reply(404)

    def _post(self, path: str, action: str | None, form: dict[str, str]) -> None:
        c = self.server.controller
        if path == "/rw/panel/ctrlstate" and action == "setctrlstate":
            if c.opmode != "AUTO":
                self._error("Operation not allowed in current operating mode")
                return
            if not c.motors_refuse:
                c.ctrlstate = form.get("ctrl-state", c.ctrlstate)
            self._reply(204)
        elif path == "/rw/rapid/execution" and action == "resetpp":
            self._reply(204)
        elif path == "/rw/rapid/execution" and action == "start":
            if c.ctrlstate != "motoron" or c.opmode != "AUTO":
                self._error("Start not allowed: motors off")
                return
            c.execstate = "running"
            self._reply(204)
        elif path == "/rw/rapid/execution" and action == "stop":
            c.execstate = "stopped"
            self._reply(204)
        elif path.startswith("/rw/rapid/tasks/") and action in ("activate", "deactivate"):
            self._reply(204)
        else:
            self._reply(404)

    def do_GET(self) -> None:
        self._handle()

    def do_POST(self) -> None:
        self._handle()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    controller: Controller


class RwsStandIn:
    """``with RwsStandIn() as rws:`` serves on 127.0.0.1:<free port>; ``rws.port``, ``rws.state``."""

    def __init__(self, controller: Controller | None = None) -> None:
        self.state = controller or Controller()
        self._server = _Server(("127.0.0.1", 0), _Handler)
        self._server.controller = self.state
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def __enter__(self) -> RwsStandIn:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5.0)


def elog_entry(seqnum: int, msgtype: int, code: int, title: str) -> dict[str, Any]:
    """One event-log entry as RWS returns it (the fields read_event_log parses)."""
    return {
        "_title": f"/rw/elog/0/{seqnum}",
        "msgtype": str(msgtype),
        "code": str(code),
        "tstamp": "2026-12-17 T  22:50:01",
        "title": title,
        "desc": "",
        "conseqs": "",
        "causes": "",
        "actions": "",
        "argc": "0",
    }
