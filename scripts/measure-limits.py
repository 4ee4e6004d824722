#!/usr/bin/env python3
"""Measures what an unauthenticated client can make a bloodscan server spend (issue 18, items
4-7), against a server binary, the same way for any version:

    scripts/measure-limits.py target/release/bloodscan-server

- parallel logins: 120 wrong passwords for one user at once from one address; how many were
  checked (401) rather than refused (429), and the server's peak RSS meanwhile;
- long names: 20 logins with 1 MiB user names; RSS and log bytes they added;
- metrics: /metrics size before and after 20,000 requests with invented HTTP methods;
- idle sockets: with the descriptor limit at 1,024, 1,100 connections that send nothing; whether
  a normal request is answered within 30 s, and how many idle sockets are still held after 15 s.

Prints one JSON object. Uses only the standard library.
"""

from __future__ import annotations

import http.client
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time

PASSWORD = "a long password for measuring"


def rss_kib(pid: int, field: str = "VmRSS") -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(binary: str, data: str, log) -> tuple[subprocess.Popen, int]:
    subprocess.run(
        [binary, "--data-dir", data, "user", "add", "ada", "--role", "admin"],
        input=PASSWORD + "\n",
        text=True,
        check=True,
        capture_output=True,
    )
    port = free_port()

    def limit_descriptors():
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    proc = subprocess.Popen(
        [binary, "--data-dir", data, "serve", "--listen", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        preexec_fn=limit_descriptors,
    )
    line = proc.stdout.readline()
    assert line.startswith("listening on"), line
    return proc, port


def request(port: int, method: str, path: str, body: bytes | None = None, timeout: float = 30):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    headers = {"Content-Type": "application/json"} if body is not None else {}
    c.request(method, path, body=body, headers=headers)
    r = c.getresponse()
    data = r.read()
    c.close()
    return r.status, data


def login(port: int, username: str, password: str) -> int:
    body = json.dumps({"username": username, "password": password}).encode()
    try:
        return request(port, "POST", "/api/v1/sessions", body)[0]
    except OSError:
        return -1


def parallel_logins(port: int, pid: int) -> dict:
    statuses: list[int] = []
    lock = threading.Lock()

    def one():
        s = login(port, "ada", "wrong password")
        with lock:
            statuses.append(s)

    before = rss_kib(pid)
    threads = [threading.Thread(target=one) for _ in range(120)]
    peak = before
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        peak = max(peak, rss_kib(pid))
        time.sleep(0.005)
    return {
        "checked_401": statuses.count(401),
        "refused_429": statuses.count(429),
        "other": len(statuses) - statuses.count(401) - statuses.count(429),
        "rss_before_mib": round(before / 1024, 1),
        "rss_peak_mib": round(peak / 1024, 1),
        "rss_after_mib": round(rss_kib(pid) / 1024, 1),
    }


def long_names(port: int, pid: int, log_path: str) -> dict:
    before = rss_kib(pid)
    log_before = os.path.getsize(log_path)
    statuses = [login(port, "n" * (1 << 20) + str(k), "x") for k in range(20)]
    return {
        "statuses": sorted(set(statuses)),
        "rss_added_mib": round((rss_kib(pid) - before) / 1024, 1),
        "log_added_kib": round((os.path.getsize(log_path) - log_before) / 1024, 1),
    }


def metrics(port: int) -> dict:
    before = len(request(port, "GET", "/metrics")[1])
    for k in range(20_000):
        try:
            request(port, f"INVENTED{k}", "/healthz")
        except OSError:
            pass
    request(port, "GET", "/metrics")
    after = len(request(port, "GET", "/metrics")[1])
    return {"bytes_before": before, "bytes_after": after}


def idle_sockets(port: int) -> dict:
    held = []
    for _ in range(1100):
        s = socket.socket()
        s.settimeout(2)
        try:
            s.connect(("127.0.0.1", port))
            held.append(s)
        except OSError:
            s.close()
    t0 = time.time()
    try:
        status = request(port, "GET", "/healthz", timeout=30)[0]
    except OSError as e:
        status = f"no answer: {e}"
    waited = round(time.time() - t0, 1)
    time.sleep(15)
    still = 0
    for s in held:
        s.setblocking(False)
        try:
            still += s.recv(1) != b""
        except BlockingIOError:
            still += 1
        except OSError:
            pass
        s.close()
    return {"opened": len(held), "healthz": status, "answered_after_s": waited, "still_held_after_15_s": still}


def main() -> None:
    binary = sys.argv[1]
    out: dict = {"binary": binary}
    # Each figure on a fresh server, so one's counts do not spill into the next.
    sections = {
        "parallel_logins": lambda port, pid, log: parallel_logins(port, pid),
        "long_names": lambda port, pid, log: long_names(port, pid, log),
        "metrics": lambda port, pid, log: metrics(port),
        "idle_sockets": lambda port, pid, log: idle_sockets(port),
    }
    for name, measure in sections.items():
        with tempfile.TemporaryDirectory() as data:
            log_path = os.path.join(data, "server.log")
            with open(log_path, "w") as log:
                proc, port = start(binary, os.path.join(data, "d"), log)
                try:
                    out[name] = measure(port, proc.pid, log_path)
                    out[name]["rss_end_mib"] = round(rss_kib(proc.pid) / 1024, 1)
                finally:
                    proc.terminate()
                    proc.wait(timeout=60)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
