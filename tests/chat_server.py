"""A small OpenAI-compatible Chat Completions server that fails on demand: the faults of a real user endpoint.

    python tests/chat_server.py [--fault 500|slow|invalid|exit] [--match TEXT] [--from_message N] [--delay S]

It prints ``PORT <n>`` once it listens (``--port 0``: a free port). A request faults when its system message
contains ``--match`` (default: any) and it has at least ``--from_message`` messages, system included (2 is the
user's first message, 4 its first reply to the agent): ``500`` answers HTTP 500, ``slow`` answers after ``--delay``
seconds, ``invalid`` answers 200 with a message whose tool-call arguments are not JSON, ``exit`` kills the server
mid-request (the connection drops, later calls are refused). Any other request gets a fixed customer reply with
``usage`` figures (words of the prompt, words of the reply). Standard library only; the tests start it as a process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

REPLY = "Yes, please go ahead."


def completion(model: str, message: dict, prompt_tokens: int) -> bytes:
    return json.dumps({
        "id": "chatcmpl-test", "object": "chat.completion", "created": 0, "model": model,
        "choices": [{"index": 0, "finish_reason": "stop", "message": message}],
        "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": len(REPLY.split()),
                  "total_tokens": prompt_tokens + len(REPLY.split())},
    }).encode()


def handler(args: argparse.Namespace):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def do_GET(self):
            self._send(200, b'{"status": "ok"}')

        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            messages = body["messages"]
            system = next((str(m.get("content")) for m in messages if m["role"] == "system"), "")
            fault = args.fault if args.match in system and len(messages) >= args.from_message else None
            if fault == "exit":
                os._exit(1)
            if fault == "500":
                return self._send(500, b'{"error": {"message": "injected server error", "type": "server_error"}}')
            if fault == "slow":
                time.sleep(args.delay)
            words = sum(len(str(m.get("content") or "").split()) for m in messages)
            message = {"role": "assistant", "content": REPLY}
            if fault == "invalid":
                message = {"role": "assistant", "content": None, "tool_calls": [
                    {"id": "call_0", "type": "function", "function": {"name": "reply", "arguments": "{not json"}}]}
            self._send(200, completion(body.get("model", ""), message, words))

        def _send(self, status: int, payload: bytes):
            try:
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)
            except (BrokenPipeError, ConnectionResetError):  # the client timed out and left
                pass

        def log_message(self, *args):
            pass

    return Handler


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--fault", choices=("500", "slow", "invalid", "exit"), default=None)
    parser.add_argument("--match", default="")
    parser.add_argument("--from_message", type=int, default=0)
    parser.add_argument("--delay", type=float, default=5.0)
    args = parser.parse_args()
    server = ThreadingHTTPServer(("127.0.0.1", args.port), handler(args))
    server.daemon_threads = True
    print(f"PORT {server.server_address[1]}", flush=True)
    sys.stdout.close()
    server.serve_forever()


if __name__ == "__main__":
    main()
