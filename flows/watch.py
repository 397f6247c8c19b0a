"""Which of a build's running tasks to settle next, through Dask's public client API only.

Prefect's states alone cannot say it: a task a worker cannot even deserialize (a module it cannot import) kills
that worker's connection before Prefect hears of the task; Dask requeues it, its Prefect state stays Pending
forever, and with no worker left nothing ever errs. A task in native code cannot be interrupted by its worker, so
a deadline is kept by killing that worker. What the watch asks Dask (a future's ``add_done_callback`` wakes it): ``Client.processing`` (which worker holds
which task), ``Client.nthreads``, ``Client.get_events("all")`` (the scheduler's ``remove-worker`` events name the
tasks a vanished worker held), ``Client.run`` and ``Client.get_worker_logs`` (the nannies' record of a death).
"""

from __future__ import annotations

import threading
import time

CHECK_EVERY_S = 2.0  # how often the scheduler is asked who runs what


def _has_started(fut) -> bool:
    try:
        return fut.state.name not in ("Pending", "Scheduled")
    except Exception:  # the engine on the worker has not even created the task run
        return False


def _signal_name(n: int) -> str:
    import signal

    try:
        return signal.Signals(n).name
    except ValueError:
        return "unknown"


def _pid_and_host() -> tuple[int, str]:
    import os
    import socket

    return os.getpid(), socket.gethostname()


def _kill_self() -> None:
    """Runs on a worker: SIGKILL its own process (nothing to wait for, no thread to join)."""
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


class Watch:
    """Finds the next job to handle without trusting Prefect states alone.

    ``jobs`` maps a Prefect future (``wrapped_future``: its Dask future) to ``(scene, stage, timeout_s)``. A job
    that Dask saw lose its worker, or that waits on a cluster with no worker, and has not started within
    ``start_timeout_s`` of its last loss is settled as lost (a task that kills each worker it runs on is Dask's to
    fail, with KilledWorker, once its retries are spent); every job is settled when it runs past its timeout, counted from when
    a worker took it (a job queued behind hundreds of others is not late; without a Dask client to ask, from its
    submission).
    """

    def __init__(self, runner, start_timeout_s: float, grace_s: float = 0.0):
        self.client = getattr(runner, "client", None)
        self.start_timeout_s, self.grace_s = start_timeout_s, grace_s
        self.since: dict = {}  # future -> when it was last seen losing a worker, or first seen workerless
        self.started: set = set()
        self.lost: dict = {}  # future -> reason
        self.began: dict = {}  # future -> when a worker took it
        self.excused: dict = {}  # task key -> worker losses this watch caused itself (it killed a timed-out task's worker under them)
        self.losses: dict = {}  # future -> worker losses seen so far (the start timeout counts from the last)
        self._checked = 0.0
        self._ended = threading.Event()  # set by a Dask future's done callback
        self._hooked: set = set()

    def _cluster(self, keys) -> dict | None:
        """Per task key: how often a worker vanished under it, whether a worker holds it; and the free threads."""
        try:
            processing = self.client.processing()
            nthreads = self.client.nthreads()
            events = self.client.get_events("all")
        except Exception:  # the scheduler is gone: the futures will say so
            return None
        held = {k for ks in processing.values() for k in ks}
        losses: dict = {}
        for _, msg in events:
            if isinstance(msg, dict) and msg.get("action") == "remove-worker" and not msg.get("expected"):
                for k in msg.get("processing-tasks", ()):
                    losses[k] = losses.get(k, 0) + 1
        idle = sum(max(0, n - len(processing.get(w, ()))) for w, n in nthreads.items())
        busy = not idle and any(processing.values())
        return {"held": held, "losses": {k: losses.get(k, 0) for k in keys}, "nthreads": sum(nthreads.values()), "busy": busy}

    def _check_starts(self, jobs: dict) -> None:
        if self.client is None:
            return
        now = time.monotonic()
        self._checked = now
        keys = {fut.wrapped_future.key: fut for fut in jobs if fut not in self.started or fut not in self.began}
        view = self._cluster(keys)
        if view is None:
            return
        for key, fut in keys.items():
            if key in view["held"] or fut.wrapped_future.done():
                self.began.setdefault(fut, now)
        for key, fut in keys.items():
            if fut in self.started:
                continue
            lost = view["losses"][key] - self.excused.get(key, 0)
            if not lost and view["nthreads"] > 0:
                self.since.pop(fut, None)
                continue
            if key not in view["held"] and view["busy"]:  # requeued after its worker died, behind busy workers: not lost
                self.since[fut] = now
                continue
            if lost > self.losses.get(fut, 0):  # a worker died under it again: Dask is still spending its retries
                self.losses[fut] = lost
                self.since[fut] = now
            waited = now - self.since.setdefault(fut, now)
            if waited > self.start_timeout_s:
                if _has_started(fut):
                    self.started.add(fut)
                elif lost:
                    self.lost[fut] = (
                        f"task could not start on a Dask worker: the worker it was sent to dropped out ({lost}x) and it never started in"
                        f" {waited:.0f} s (a worker that cannot deserialize a task, e.g. a module it cannot import,"
                        f" does this; see the worker's log; {self.deaths(wait_s=10.0)})"  # a worker may not have died at all: a short look
                    )
                else:
                    self.lost[fut] = f"task could not start: no Dask worker left to run it for {waited:.0f} s (see the workers' logs)"

    def next(self, jobs: dict, poll_s: float = CHECK_EVERY_S):
        """The next job that is done, lost or past its deadline; sleeps until a job's future is done in between."""
        while True:
            self._ended.clear()  # before looking: a future done from here on wakes the wait below
            now = time.monotonic()
            deadlines = []
            for fut, job in jobs.items():
                if fut not in self._hooked:
                    self._hooked.add(fut)
                    fut.wrapped_future.add_done_callback(lambda _: self._ended.set())
                began = self.began.setdefault(fut, now) if self.client is None else self.began.get(fut, float("inf"))
                if fut.wrapped_future.done() or now > began + job[2] or fut in self.lost:
                    self._hooked.discard(fut)
                    return fut
                deadlines.append(began + job[2])
            if now - self._checked > CHECK_EVERY_S:
                self._check_starts(jobs)
                continue
            self._ended.wait(max(0.01, min(poll_s, CHECK_EVERY_S - (now - self._checked), min(deadlines) - now + 0.01)))

    def reason(self, fut, stage: str, timeout_s: float) -> str | None:
        """Why a job ended without a Prefect state to read: it never started, erred in Dask, or ran past its deadline."""
        w = fut.wrapped_future
        if fut in self.lost:
            w.cancel()
            return f"{stage} {self.lost.pop(fut)}"
        if not w.done():
            stopped = self._stop(fut)
            return f"{stage} ran past its {timeout_s:.0f} s timeout (+{self.grace_s:.0f} s grace); {stopped}"
        if w.status == "error":
            exc = w.exception()
            if type(exc).__name__ == "KilledWorker":
                return f"{stage}: every Dask worker that ran it died (Dask retried it on others; {self.deaths()}); {exc}"
            return f"{stage} task failed in Dask before Prefect could record it ({type(exc).__name__}: {exc})"
        return None

    def deaths(self, wait_s: float = 120.0) -> str:
        """How the cluster's workers died, as their nannies logged it (a signal names a crash in native code). A nanny
        is reachable only while its worker is registered, so workers being restarted are waited for: until a nanny
        has logged a death, ``wait_s`` at most (a bound, not an expected wait: on a loaded machine a restart takes tens
        of seconds, and 10 s here read "no nanny logged a worker death" while every worker was restarting)."""
        if self.client is None:
            return "no Dask client to ask how"
        deadline, asked = time.monotonic() + wait_s, False
        while True:
            try:
                logs = self.client.get_worker_logs(n=200, nanny=True)
            except Exception:  # noqa: BLE001 - a cluster without nannies, or gone
                return "the nannies' logs could not be read"
            asked = asked or bool(logs)
            lines = [m for entries in logs.values() for _, m in entries if "Worker process" in m and ("signal" in m or "exited" in m)]
            if lines or time.monotonic() > deadline:
                break
            time.sleep(1.0)
        if not asked:
            return f"no worker came back within {wait_s:.0f} s, so no nanny could be asked how they died"
        if not lines:
            return "no nanny logged a worker death"
        sig = {int(m.rsplit(" ", 1)[-1]) for m in lines if "killed by signal" in m and m.rsplit(" ", 1)[-1].isdigit()}
        names = ", ".join(f"{n} = {_signal_name(n)}" for n in sorted(sig))
        last = lines[0].split(" - ")[-1]  # newest first
        return f"{len(lines)} worker deaths logged, the last: {last!r}" + (f" (signal {names})" if names else "")

    def _worker_of(self, key) -> tuple[str | None, list]:
        """The worker that holds task ``key`` (None when none does) and the other tasks it holds."""
        try:
            processing = self.client.processing()
        except Exception:  # the scheduler is gone: so is the work
            return None, []
        for worker, keys in processing.items():
            if key in keys:
                return worker, [k for k in keys if k != key]
        return None, []

    def _stop(self, fut) -> str:
        """Cancel a job past its deadline and end the work itself: a Dask worker cannot interrupt a running task (native
        code least of all, and a graceful restart waits for it), so the worker process that runs it is killed and its
        nanny starts a new one (the build removes the stage's output once the cluster is closed). Says what was done."""
        w = fut.wrapped_future
        worker, others = self._worker_of(w.key) if self.client is not None else (None, [])
        w.cancel()
        if not worker:
            return "the task was cancelled"
        for k in others:  # their worker vanishes under them by our hand: not a sign they cannot start
            self.excused[k] = self.excused.get(k, 0) + 1
        try:  # a graceful restart would wait for the running task to finish (it joins the worker's threads): kill it
            pid, host = self.client.run(_pid_and_host, workers=[worker])[worker]
        except Exception as e:  # noqa: BLE001 - said in the reason
            return f"the task was cancelled, but its worker {worker} could not be reached ({type(e).__name__}): it may still run"
        if (pid, host) == _pid_and_host():
            return f"the task was cancelled, but its worker {worker} runs in this process: it may still run"
        try:
            self.client.run(_kill_self, workers=[worker], wait=False)
        except Exception:  # noqa: BLE001 - the worker died while answering: as intended
            pass
        return f"the task was cancelled and its worker {worker} killed to stop it (its nanny starts a new one)"
