#!/usr/bin/env python3
"""Dom0 command server for viresad's real-Xen tests (reached through QEMU's hostfwd, bound
on the host to 127.0.0.1 only).

POST /run with a shell command as body (header X-Timeout: seconds) -> JSON
{"rc": int, "stdout": str, "stderr": str}; GET / -> "ok".
"""

import http.server
import json
import socketserver
import subprocess


class Handler(http.server.BaseHTTPRequestHandler):
    def do_POST(self):
        command = self.rfile.read(int(self.headers.get("Content-Length", 0))).decode()
        timeout = float(self.headers.get("X-Timeout", "300"))
        try:
            proc = subprocess.run(
                command, shell=True, capture_output=True, timeout=timeout, stdin=subprocess.DEVNULL
            )
            result = {
                "rc": proc.returncode,
                "stdout": proc.stdout.decode(errors="replace"),
                "stderr": proc.stderr.decode(errors="replace"),
            }
        except subprocess.TimeoutExpired as exc:
            result = {
                "rc": -1,
                "stdout": (exc.stdout or b"").decode(errors="replace"),
                "stderr": "timeout",
            }
        self._send(json.dumps(result).encode(), "application/json")

    def do_GET(self):
        self._send(b"ok\n", "text/plain")

    def _send(self, body, ctype):
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


class Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True


if __name__ == "__main__":
    Server(("0.0.0.0", 8000), Handler).serve_forever()
