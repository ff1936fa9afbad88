"""The soak and chaos bench: Redis, the encoder and the trainer together for `--minutes`, under load, with faults on
a schedule; then whether anything was lost, corrupt or changed. `bench/soak.md` says what it measured.

    .venv/bin/python bench/soak.py --minutes 30 --out bench/results/soak            # SmolLM2, the real thing
    .venv/bin/python bench/soak.py --minutes 3 --model tiny-random --out /tmp/soak  # the short version

Load: encode clients (cache hits and misses), a CLEVR-Robot run and a BabyAI run with live missions, a grid of
runs queued behind them, the pages polled. Faults: the encoder SIGKILLed and restarted (twice), Redis restarted,
Redis flushed, the trainer SIGKILLed and restarted, a run's Ray worker killed, the encoder slowed (a delaying
proxy in front of it). Like a user, the bench resumes a run the trainer reports failed and resumable, and a client
retries what was refused with a Retry-After or lost with a connection.

Written to `--out`: `summary.json` (every figure below), `report.md`, `memory.png`. The same runs train at the
same time on a second trainer that no fault touches (the twins), and each run's evaluations are compared with its
twin's.
"""

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

import httpx

from inclet.shared.process import Service, free_port, start_service

HITS = [f"Push the {a} ball behind the {b} ball" for a, b in [("red", "blue"), ("green", "purple"), ("cyan", "red")]]
HITS += ["Turn on the light switch", "Open the slide cabinet", "Move the kettle", "Go to the red ball"]
CLIENT_DEADLINE_S = 180.0  # a client retries one request this long before it counts as unanswered


class Redis:
    """A Redis of the bench's own, on a free port, that the bench restarts and flushes."""

    def __init__(self, folder: Path) -> None:
        self.port = free_port()
        self.folder = folder
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        args = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"]
        self.process = subprocess.Popen(args, cwd=self.folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(300):  # a busy host may take a while
            if self.cli("ping") == "PONG":
                return
            time.sleep(0.1)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait()

    def cli(self, *command: str) -> str:
        done = subprocess.run(["redis-cli", "-p", str(self.port), *command], capture_output=True, text=True)
        return done.stdout.strip()


class DelayProxy:
    """A TCP proxy in front of the encoder that can hold each new connection back by `delay_s` (a slow encoder)."""

    def __init__(self, upstream_port: int) -> None:
        self.port = free_port()
        self.upstream_port = upstream_port
        self.delay_s = 0.0
        self._loop = asyncio.new_event_loop()
        threading.Thread(target=self._loop.run_forever, daemon=True).start()
        asyncio.run_coroutine_threadsafe(self._serve(), self._loop).result(timeout=10)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    async def _serve(self) -> None:
        await asyncio.start_server(self._handle, "127.0.0.1", self.port)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await asyncio.sleep(self.delay_s)
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return

        async def pipe(source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
            with suppress(OSError, asyncio.IncompleteReadError):
                while data := await source.read(65536):
                    sink.write(data)
                    await sink.drain()
            with suppress(OSError):
                sink.close()

        await asyncio.gather(pipe(reader, up_writer), pipe(up_reader, writer))


class Stack:
    """The three services, each restartable on its own port."""

    def __init__(self, out: Path, model: str) -> None:
        self.out = out
        self.redis = Redis(out)
        self.encoder_port, self.trainer_port = free_port(), free_port()
        self.proxy = DelayProxy(self.encoder_port)
        self.model = model
        self.runs_dir = out / "runs"
        self.encoder: Service | None = None
        self.trainer: Service | None = None
        self.starts: dict[str, int] = {"encoder": 0, "trainer": 0}

    def start_encoder(self) -> None:
        env = {"INCLET_ENCODER_MODEL": self.model, "INCLET_ENCODER_REDIS_URL": self.redis.url}
        self.starts["encoder"] += 1
        log = self.out / f"encoder-{self.starts['encoder']}.log"
        self.encoder = start_service("inclet-encoder", env, port=self.encoder_port, log_path=log, timeout_s=600)

    def start_trainer(self) -> None:
        env = {"INCLET_TRAINER_RUNS_DIR": str(self.runs_dir), "INCLET_TRAINER_ENCODER_URL": self.proxy.url}
        self.starts["trainer"] += 1
        log = self.out / f"trainer-{self.starts['trainer']}.log"
        self.trainer = start_service("inclet-trainer", env, port=self.trainer_port, log_path=log, timeout_s=600)

    def start_twin_trainer(self) -> Service:
        """A second trainer, on its own runs folder and local Ray, that no fault touches: it trains the twins. It asks
        the encoder directly, not through the slowing proxy; an encoder that restarts only delays its runs (the
        vectors are the same for the same request)."""
        env = {
            "INCLET_TRAINER_RUNS_DIR": str(self.out / "twin-runs"),
            "INCLET_TRAINER_ENCODER_URL": f"http://127.0.0.1:{self.encoder_port}",
        }
        return start_service("inclet-trainer", env, log_path=self.out / "twin-trainer.log", timeout_s=600)

    def kill(self, service: Service) -> None:
        """SIGKILL: no shutdown hook runs, as when a host loses a process."""
        service.process.kill()
        service.process.wait()

    def stop(self) -> None:
        for service in (self.trainer, self.encoder):
            if service is not None:
                service.stop()
        self.redis.stop()


# --- load ------------------------------------------------------------------------------------------------------


class Recorder:
    """Every client request: when, what, how it ended, how long it took, how many attempts it needed."""

    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []
        self.lock = threading.Lock()

    def add(self, **record: Any) -> None:
        with self.lock:
            self.requests.append(record)


def encode_client(url: str, recorder: Recorder, stop: threading.Event, seed: int, misses: list[int]) -> None:
    """Mostly cache hits, now and then an instruction never seen (a miss), each retried until answered."""
    rng = random.Random(seed)
    with httpx.Client(base_url=url, timeout=120) as client:
        while not stop.is_set():
            if rng.random() < 0.85:
                body = {"instruction": rng.choice(HITS), "method": "inclet"}
            else:
                misses[0] += 1
                body = {"instruction": f"Push the red ball behind the blue ball, take {seed}-{misses[0]}",
                        "method": rng.choice(["llm", "inclet"])}  # fmt: skip
            recorder.add(**send_until_answered(client, "POST", "/encode", json=body), kind="encode")
            stop.wait(rng.uniform(0.2, 0.8))


def page_poller(url: str, recorder: Recorder, stop: threading.Event, run_ids: list[str]) -> None:
    with httpx.Client(base_url=url, timeout=60) as client:
        while not stop.is_set():
            for path in ["/ui/runs/table", *(f"/ui/runs/{r}/live" for r in run_ids)]:
                recorder.add(**send_until_answered(client, "GET", path), kind="page")
            stop.wait(2.0)


def send_until_answered(client: httpx.Client, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
    """One logical request: retried after a 429 or 503 (waiting its Retry-After) or a lost connection, until it is
    answered or `CLIENT_DEADLINE_S` passes. Returns what happened."""
    start = time.time()
    attempts, refused, lost = 0, 0, 0
    while True:
        attempts += 1
        sent = time.perf_counter()
        try:
            response = client.request(method, path, **kwargs)
        except httpx.HTTPError:
            lost += 1
            response = None
        latency = time.perf_counter() - sent
        if response is not None and response.status_code not in (429, 503):
            cached = response.json().get("results", [{}])[0].get("cached") if path == "/encode" else None
            return {
                "t": start,
                "path": path,
                "status": response.status_code,
                "latency_s": latency,
                "attempts": attempts,
                "refused": refused,
                "lost": lost,
                "cached": cached,
                "answered": True,
            }
        if response is not None:
            refused += 1
            if "retry-after" not in response.headers:
                return {"t": start, "path": path, "status": response.status_code, "attempts": attempts,
                        "answered": False, "why": "refused without Retry-After"}  # fmt: skip
            wait = float(response.headers["retry-after"])
        else:
            wait = min(2.0**lost * 0.25, 5.0)
        if time.time() + wait - start > CLIENT_DEADLINE_S:
            return {"t": start, "path": path, "status": None, "attempts": attempts, "answered": False,
                    "why": "deadline"}  # fmt: skip
        time.sleep(wait)


# --- runs ------------------------------------------------------------------------------------------------------


def run_requests(minutes: float) -> list[dict[str, Any]]:
    """The runs the soak trains, sized to train through the faults: a CLEVR-Robot run and a BabyAI run with live
    missions, and a grid of four small runs queued behind them (Ray trains as many at once as there are CPUs)."""

    def budget(per_minute: int) -> int:
        return max(2, round(per_minute * minutes / 2048)) * 2048

    clevr, babyai, grid = budget(40_000), budget(15_000), budget(4_000)
    few = {"eval_episodes": 20}
    return [
        {"env": "clevr_robot", "method": "sentence", "budget": clevr, "overrides": {**few, "eval_every": clevr // 4}},
        # its live missions waited for, not redrawn: a redrawn episode depends on the encoder's speed, so only a
        # run that waits can be compared with its twin
        {
            "env": "babyai_gotolocal",
            "method": "sentence",
            "budget": babyai,
            "overrides": {**few, "eval_every": babyai // 4, "live_instructions": "wait"},
        },
        {"env": "clevr_robot", "method": "oracle", "budget": grid, "seeds": [1, 2], "overrides": few},
        {"env": "clevr_robot", "method": "onehot", "budget": grid, "seeds": [1, 2], "overrides": few},
    ]


def submit(url: str, requests: list[dict[str, Any]]) -> list[str]:
    ids = []
    with httpx.Client(base_url=url, timeout=120) as client:
        for body in requests:
            answer = client.post("/runs", json=body)
            answer.raise_for_status()
            ids += [run["id"] for run in answer.json()]
    return ids


def states(url: str, run_ids: list[str]) -> dict[str, dict[str, Any]]:
    """The runs' states; asked again while the trainer does not answer (a restart, a busy host), for up to
    `CLIENT_DEADLINE_S`."""
    deadline = time.time() + CLIENT_DEADLINE_S
    while True:
        try:
            with httpx.Client(base_url=url, timeout=60) as client:
                return {r: client.get(f"/runs/{r}").raise_for_status().json() for r in run_ids}
        except httpx.HTTPError:
            if time.time() > deadline:
                raise
            time.sleep(2)


MAX_RESUMES = 5  # per run: a run that keeps failing for a reason of its own is reported, not retried for ever


def resume_failed(url: str, run_ids: list[str], log: list[dict[str, Any]]) -> None:
    """What a user does after a fault: resume each run the trainer reports failed or stopped (from its latest
    checkpoint, or from the start when it had none)."""
    with httpx.Client(base_url=url, timeout=60) as client:
        for run_id, state in states(url, run_ids).items():
            tries = sum(r["resumed"] == run_id for r in log)
            if state["status"] in ("FAILED", "STOPPED") and tries < MAX_RESUMES:
                try:
                    answer = client.post(f"/runs/{run_id}/resume")
                except httpx.HTTPError:  # the trainer went away meanwhile: the next round asks again
                    continue
                log.append({"t": time.time(), "resumed": run_id, "status": answer.status_code,
                            "error": state.get("error"), "had_checkpoint": state.get("resumable")})  # fmt: skip


def wait_finished(url: str, run_ids: list[str], timeout_s: float, resumes: list[dict[str, Any]]) -> dict[str, Any]:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        resume_failed(url, run_ids, resumes)
        now = states(url, run_ids)
        if all(s["status"] == "SUCCEEDED" for s in now.values()):
            return now
        time.sleep(3)
    return states(url, run_ids)


# --- faults ----------------------------------------------------------------------------------------------------


def faults(stack: Stack, run_ids: list[str], minutes: float, slow_s: float) -> list[tuple[float, str, Any]]:
    """The schedule: (fraction of the soak, name, action)."""

    def kill_encoder() -> str:
        assert stack.encoder is not None
        stack.kill(stack.encoder)
        stack.start_encoder()
        return "encoder SIGKILLed and restarted"

    def restart_redis() -> str:
        stack.redis.stop()
        time.sleep(2)
        stack.redis.start()
        return "Redis killed and restarted empty"

    def flush_redis() -> str:
        return f"FLUSHALL: {stack.redis.cli('flushall')}"

    def kill_trainer() -> str:
        assert stack.trainer is not None
        stack.kill(stack.trainer)
        time.sleep(3)  # its local Ray and the runs' workers go with it
        stack.start_trainer()
        return "trainer SIGKILLed and restarted"

    def kill_ray_worker() -> str:
        running = [s for s in states(stack.trainer.url, run_ids).values() if s["status"] == "RUNNING" and s["pid"]]
        if not running:
            return "no run was training: nothing killed"
        os.kill(running[0]["pid"], signal.SIGKILL)
        return f"Ray worker {running[0]['pid']} of {running[0]['id']} SIGKILLed"

    def slow_encoder() -> str:
        stack.proxy.delay_s = slow_s
        time.sleep(max(10.0, minutes * 60 * 0.06))
        stack.proxy.delay_s = 0.0
        return f"every new encoder connection held {slow_s:.0f} s, for {max(10.0, minutes * 60 * 0.06):.0f} s"

    return [
        (0.12, "encoder-kill", kill_encoder),
        (0.22, "redis-restart", restart_redis),
        (0.32, "redis-flushall", flush_redis),
        (0.42, "trainer-kill", kill_trainer),
        (0.55, "ray-worker-kill", kill_ray_worker),
        (0.65, "slow-encoder", slow_encoder),
        (0.80, "encoder-kill", kill_encoder),
    ]


# --- measurements ----------------------------------------------------------------------------------------------


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def memory_sampler(stack: Stack, samples: list[dict[str, Any]], stop: threading.Event) -> None:
    while not stop.wait(5.0):
        row: dict[str, Any] = {"t": time.time()}
        for name, service in (("encoder", stack.encoder), ("trainer", stack.trainer)):
            if service is not None:
                row[name] = rss_mb(service.process.pid)
                row[f"{name}_start"] = stack.starts[name]
        samples.append(row)


def growth(samples: list[dict[str, Any]], name: str, warm_up_s: float) -> dict[str, Any]:
    """RSS growth of the service's last process, from `warm_up_s` after it started to the end."""
    last = max((s[f"{name}_start"] for s in samples if s.get(name)), default=None)
    series = [s for s in samples if s.get(f"{name}_start") == last and s.get(name)]
    if len(series) < 2:
        return {"samples": len(series)}
    warm = [s for s in series if s["t"] - series[0]["t"] >= warm_up_s] or series[-2:]
    first, end = warm[0][name], series[-1][name]
    return {"process": last, "warm_mb": round(first, 1), "end_mb": round(end, 1),
            "growth": round(end / first - 1, 4), "samples": len(series)}  # fmt: skip


def latency(requests: list[dict[str, Any]], spans: list[tuple[float, float]]) -> dict[str, Any]:
    """Cache-hit latency (one attempt, served from the cache) during the faults' spans and between them."""
    hits = [r for r in requests if r.get("cached") and r["attempts"] == 1]
    during = [r["latency_s"] for r in hits if any(a <= r["t"] <= b for a, b in spans)]
    between = [r["latency_s"] for r in hits if not any(a <= r["t"] <= b for a, b in spans)]

    def stats(values: list[float]) -> dict[str, Any]:
        if not values:
            return {"n": 0}
        ordered = sorted(values)
        p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
        return {"n": len(values), "p50_ms": round(1000 * statistics.median(values), 1), "p99_ms": round(1000 * p99, 1)}

    return {"during_faults": stats(during), "between_faults": stats(between)}


def integrity(runs_dir: Path) -> dict[str, Any]:
    """Every JSON file of every run folder parses; every checkpoint, and its training state, loads."""
    from stable_baselines3 import PPO

    from inclet.trainer.run.checkpoints import read_training_state

    bad: list[str] = []
    checkpoints = 0
    for path in runs_dir.rglob("*.json"):
        try:
            json.loads(path.read_text())
        except (ValueError, OSError) as exc:
            bad.append(f"{path.relative_to(runs_dir)}: {exc}")
    for path in runs_dir.rglob("checkpoints/ppo_*.zip"):
        checkpoints += 1
        try:
            PPO.load(path, device="cpu")
            read_training_state(path)  # the envs mid-episode, as a resume reads them
        except Exception as exc:  # any reason a checkpoint cannot load is a finding
            bad.append(f"{path.relative_to(runs_dir)}: {type(exc).__name__}: {exc}")
    return {"json_files": len(list(runs_dir.rglob("*.json"))), "checkpoints": checkpoints, "corrupt": bad}


def compare_twins(stack: Stack, soak_ids: list[str], twin_ids: list[str]) -> dict[str, Any]:
    """Each soak run's evaluations against its twin's: the same request, trained on a trainer no fault touched."""
    compared = {}
    for soak_id, twin_id in zip(soak_ids, twin_ids, strict=True):
        ours = _evaluations(stack.runs_dir / soak_id)
        theirs = _evaluations(stack.out / "twin-runs" / twin_id)
        differ = [a["steps"] for a, b in zip(ours, theirs, strict=False) if _scores(a) != _scores(b)]
        compared[soak_id] = {
            "twin": twin_id,
            "evaluations": len(ours),
            "twin_evaluations": len(theirs),
            "differ_at_steps": differ,
            # from a checkpoint, or started again from scratch (killed before its first checkpoint)
            "resumed": "resuming from" in _log(stack.runs_dir / soak_id),
            "restarted": _log(stack.runs_dir / soak_id).count(f"run {soak_id} on ") > 1,
        }
    return compared


def _evaluations(run_dir: Path) -> list[dict[str, Any]]:
    with suppress(FileNotFoundError, ValueError):
        return json.loads((run_dir / "evaluations.json").read_text())
    return []


def _scores(record: dict[str, Any]) -> tuple:
    return tuple((s, record[s]["success_rate"], record[s]["mean_return"]) for s in ("train", "test") if s in record)


def _log(run_dir: Path) -> str:
    with suppress(FileNotFoundError):
        return (run_dir / "train.log").read_text()
    return ""


def plot_memory(samples: list[dict[str, Any]], timeline: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = samples[0]["t"] if samples else 0.0
    fig, ax = plt.subplots(figsize=(10, 4), dpi=110)
    for name, colour in (("encoder", "C0"), ("trainer", "C1")):
        points = [((s["t"] - start) / 60, s[name]) for s in samples if s.get(name)]
        if points:
            ax.plot(*zip(*points, strict=True), ".", ms=2, color=colour, label=f"{name} RSS (MB)")
    for fault in timeline:
        ax.axvline((fault["t"] - start) / 60, color="grey", lw=0.8, ls="--")
        ax.text((fault["t"] - start) / 60, ax.get_ylim()[1], fault["name"], rotation=90, va="top", fontsize=7)
    ax.set_xlabel("minutes")
    ax.set_ylabel("resident memory (MB)")
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --- the soak --------------------------------------------------------------------------------------------------


def soak(out: Path, minutes: float, model: str, clients: int, slow_s: float) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    stack = Stack(out, model)
    recorder, samples, resumes, timeline = Recorder(), [], [], []
    stop = threading.Event()
    stack.redis.start()
    stack.start_encoder()
    stack.start_trainer()
    twin_trainer = stack.start_twin_trainer()
    try:
        requests = run_requests(minutes)
        run_ids = submit(stack.trainer.url, requests)
        twin_ids = submit(twin_trainer.url, requests)
        started = time.time()
        threads = [threading.Thread(target=memory_sampler, args=(stack, samples, stop), daemon=True)]
        threads += [
            threading.Thread(target=encode_client, args=(stack.proxy.url, recorder, stop, i, [0]), daemon=True)
            for i in range(clients)
        ]
        pages = f"http://127.0.0.1:{stack.trainer_port}"  # the port outlives the trainer's restarts
        threads.append(threading.Thread(target=page_poller, args=(pages, recorder, stop, run_ids[:2]), daemon=True))
        for thread in threads:
            thread.start()
        for fraction, name, action in faults(stack, run_ids, minutes, slow_s):
            while time.time() < started + fraction * minutes * 60:
                resume_failed(stack.trainer.url, run_ids, resumes)
                time.sleep(2)
            began = time.time()
            print(f"[{(began - started) / 60:5.1f} min] {name}", flush=True)
            what = action()
            timeline.append({"t": began, "end": time.time(), "name": name, "what": what})
            print(f"           {what}", flush=True)
        while time.time() < started + minutes * 60:
            resume_failed(stack.trainer.url, run_ids, resumes)
            time.sleep(2)
        stop.set()
        for thread in threads:
            thread.join(timeout=CLIENT_DEADLINE_S + 10)
        final = wait_finished(stack.trainer.url, run_ids, max(600.0, minutes * 60), resumes)
        soak_s = time.time() - started
        twins_final = wait_finished(twin_trainer.url, twin_ids, max(600.0, minutes * 60), [])
    finally:
        stop.set()
        twin_trainer.stop()
        stack.stop()
    # Each fault's span: from its start until a minute after it ended (the stack settling), for the latency split.
    spans = [(f["t"], f["end"] + 60) for f in timeline]
    summary = {
        "started": started,
        "minutes": round(soak_s / 60, 1),
        "model": model,
        "faults": timeline,
        "fault_kinds": sorted({f["name"] for f in timeline}),
        "resumes": resumes,
        "runs": {
            r: {k: s.get(k) for k in ("status", "env", "method", "seed", "steps", "error")} for r, s in final.items()
        },
        "runs_finished": sum(s["status"] == "SUCCEEDED" for s in final.values()),
        "requests": {
            "total": len(recorder.requests),
            "answered": sum(r["answered"] for r in recorder.requests),
            "unanswered": [r for r in recorder.requests if not r["answered"]],
            "retried_after_refusal": sum(r.get("refused", 0) > 0 for r in recorder.requests),
            "retried_after_lost_connection": sum(r.get("lost", 0) > 0 for r in recorder.requests),
            "server_errors": sum((r.get("status") or 0) >= 500 for r in recorder.requests),
            "encode_misses": sum(r.get("cached") is False for r in recorder.requests),
        },
        "hit_latency": latency(recorder.requests, spans),
        "memory": {name: growth(samples, name, min(300.0, minutes * 60 / 6)) for name in ("encoder", "trainer")},
        "integrity": integrity(stack.runs_dir),
    }
    summary["twins"] = compare_twins(stack, run_ids, twin_ids)
    summary["twins_finished"] = sum(s["status"] == "SUCCEEDED" for s in twins_final.values())
    summary["twins_equal"] = sum(
        not t["differ_at_steps"] and t["evaluations"] == t["twin_evaluations"] for t in summary["twins"].values()
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    (out / "memory.json").write_text(json.dumps(samples) + "\n")
    plot_memory(samples, timeline, out / "memory.png")
    (out / "report.md").write_text(report(summary))
    return summary


def report(summary: dict[str, Any]) -> str:
    r = summary["requests"]
    lines = [
        f"# Soak: {summary['minutes']} min, {summary['model']}", "",
        f"- faults: {len(summary['faults'])} of {len(summary['fault_kinds'])} kinds; runs finished "
        f"{summary['runs_finished']} of {len(summary['runs'])}; resumes {len(summary['resumes'])}",
        f"- client requests: {r['total']}, answered {r['answered']}, unanswered {len(r['unanswered'])}, 5xx "
        f"{r['server_errors']}; retried after a 429/503 {r['retried_after_refusal']}, after a lost connection "
        f"{r['retried_after_lost_connection']}",
        f"- hit latency: {summary['hit_latency']}",
        f"- memory: {summary['memory']}",
        f"- integrity: {summary['integrity']['json_files']} JSON files, {summary['integrity']['checkpoints']} "
        f"checkpoints, corrupt: {summary['integrity']['corrupt'] or 'none'}", "",
        "| minute | fault | what happened |", "|---|---|---|",
    ]  # fmt: skip
    start = summary["started"]
    for fault in summary["faults"]:
        lines.append(f"| {(fault['t'] - start) / 60:.1f} | {fault['name']} | {fault['what']} |")
    lines += ["", "| run | status | interrupted | evaluations equal to its twin's |", "|---|---|---|---|"]
    for run_id, twin in summary["twins"].items():
        if twin["differ_at_steps"]:
            same = f"no, from step {twin['differ_at_steps'][0]}"
        else:
            same = "yes" if twin["evaluations"] == twin["twin_evaluations"] else "counts differ"
        how = "resumed from a checkpoint" if twin["resumed"] else "started again" if twin["restarted"] else "no"
        lines.append(f"| {run_id} | {summary['runs'][run_id]['status']} | {how} | {same} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="How long the load and faults last (default 30).")
    parser.add_argument(
        "--model", default="smollm2", help="The encoder's model (default smollm2; tiny-random: the short version)."
    )
    parser.add_argument("--clients", type=int, default=2, help="Encode clients (default 2).")
    parser.add_argument("--slow-s", type=float, default=3.0, help="Delay of the slow-encoder fault (default 3 s).")
    parser.add_argument("--out", type=Path, required=True, help="Folder for summary.json, report.md, memory.png.")
    args = parser.parse_args()
    summary = soak(args.out, args.minutes, args.model, args.clients, args.slow_s)
    print((args.out / "report.md").read_text())
    ok = summary["runs_finished"] == len(summary["runs"]) and not summary["requests"]["unanswered"]
    ok = ok and not summary["integrity"]["corrupt"] and not summary["requests"]["server_errors"]
    ok = ok and summary["twins_equal"] == len(summary["twins"])
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    socket.setdefaulttimeout(120)
    main()
