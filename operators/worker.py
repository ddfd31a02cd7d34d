"""Long core calls off Blender's main thread, shared by the lights reconstruction
(`facelight.reconstruct_lights`) and the appearance fit (`facelight.fit_appearance`).

A `Job` runs its `work()` in a daemon worker thread that never touches bpy; it talks to the main
thread only through `events`, a queue of ("progress", ...), ("done", ...), ("cancelled",) and
("error", message), and `cancel`, an Event the main thread sets. A `JobOperator` (a mixin for a
bpy.types.Operator) runs one: invoke() starts the thread, a 0.1 s window timer and the window's
progress cursor; modal() drains the queue on each tick (progress into the panel state and the
status bar); Esc, or the job's `cancel` set elsewhere (a Cancel button), ends the operator at once
and keeps the earlier results (the worker stops at its next progress report or cancel check and
is reaped by a timer); the done or error event ends it. In background mode, or called with
EXEC_DEFAULT, execute() runs the job to completion on the calling thread.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
import traceback

import bpy

from ..facelight_addon.base.errors import FaceLightError


class Cancelled(Exception):
    """Raised in the worker once the main thread has set the job's `cancel`."""


class Job:
    """One core call in a worker thread. A subclass implements `work()` and reports progress with
    `post(...)` (printed as well when `echo`, as execute() runs it)."""

    thread_name = "FaceLight job"

    def __init__(self, echo: bool = False):
        self.echo = echo
        self.events: queue.Queue = queue.Queue()
        self.cancel = threading.Event()
        self.started = time.perf_counter()
        self._last = None
        self.thread = threading.Thread(target=self.run, name=self.thread_name, daemon=True)

    def work(self) -> tuple:
        """The core call (worker thread: no bpy here): the "done" event's payload. Raises
        Cancelled when stopped, FaceLightError with a message worded for the user."""
        raise NotImplementedError

    def describe(self, *payload) -> str:
        """A progress event's payload as one line of the echo."""
        return " ".join(map(str, payload))

    def stopped(self) -> None:
        """Main thread, once a cancelled worker has stopped: remove what it left behind."""

    def post(self, *payload) -> None:
        """One progress report (the same as the one before is dropped)."""
        if payload == self._last:
            return
        self._last = payload
        self.events.put(("progress", *payload))
        if self.echo:
            print(f"facelight: {self.describe(*payload)}", flush=True)

    def run(self) -> None:
        try:
            self.events.put(("done", *self.work()))
        except Cancelled:
            self.events.put(("cancelled",))
        except FaceLightError as err:
            self.events.put(("error", str(err)))
        except Exception as err:  # noqa: BLE001 - reported in Blender, with the traceback on stderr
            traceback.print_exc()
            self.events.put(("error", f"{type(err).__name__}: {err}"))

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.started


class Jobs:
    """The running job of one operator (`active`, at most one) and its cancelled jobs whose worker
    has not stopped yet (`stopping`), reaped by a 0.5 s timer. `on_reap` runs on each reaper tick."""

    def __init__(self, on_reap=None):
        self.active: Job | None = None
        self.stopping: list[Job] = []
        self.on_reap = on_reap
        self._timer = self._reap  # one bound method: what bpy.app.timers knows the timer by

    def stop(self, job: Job) -> None:
        """Forget a cancelled job once its worker has stopped."""
        self.stopping.append(job)
        if not bpy.app.timers.is_registered(self._timer):
            bpy.app.timers.register(self._timer, first_interval=0.5)

    def _reap(self):
        """Timer (running Python on the main thread now and then also lets the worker have the GIL)."""
        for job in list(self.stopping):
            if not job.thread.is_alive():
                job.stopped()
                self.stopping.remove(job)
        if self.on_reap is not None:
            self.on_reap()
        return 0.5 if self.stopping else None


def one_line(text) -> str:
    return " ".join(str(text).split())


class JobOperator:
    """Mixin for a bpy.types.Operator that runs a Job (see the module docstring).

    A subclass sets the class attributes below and implements `make_job` (the job, or None when
    it has reported why not), `on_progress` (a progress event's payload into the panel state) and
    `finish` (the done event's payload into the scene; returns the operator's result)."""

    # (no annotations here: Blender reads a mixin's annotations as properties)
    jobs = None  #: Jobs: the operator's running and stopping jobs
    state_name = ""  #: the scene's panel state: has running, progress and progress_text
    noun = ""  #: "fit": "A fit is running", "Fit failed: ..."
    status_prefix = ""  #: the status bar: "<prefix>: <status>  (Esc to cancel)"
    cancelled_text = ""  #: the panel's progress text after a cancel
    cancelled_report = ""  #: the warning reported after a cancel
    one_line_errors = False  #: fold a failure's message into one line

    def make_job(self, context, echo: bool) -> Job | None:
        raise NotImplementedError

    def on_progress(self, state, job, *payload) -> None:
        raise NotImplementedError

    def finish(self, context, job, *result) -> set:
        raise NotImplementedError

    def start_text(self, job) -> str:
        """The panel's progress text before the first progress report."""
        return "starting"

    def status(self, state, elapsed: float) -> str:
        return f"{state.progress_text} · {100 * state.progress:.0f} % ({elapsed:.0f} s)"

    @staticmethod
    def redraw(context) -> None:
        pass

    # --- the machinery -------------------------------------------------------------------------
    @classmethod
    def poll_idle(cls, context) -> bool:
        """No job of this operator running or stopping (poll message set when there is)."""
        if cls.jobs.active is not None:
            cls.poll_message_set(f"A {cls.noun} is running (Esc cancels it)")
            return False
        if cls.jobs.stopping:
            cls.poll_message_set(f"The cancelled {cls.noun} is still stopping")
            return False
        return True

    @classmethod
    def poll_inputs(cls, context, why_no_capture, why_not) -> bool:
        """The job operators' poll: no capture (`why_no_capture(context)`), a job of this operator
        running, or its inputs missing (`why_not(context)`) disable it, the reason in the tooltip."""
        why = why_no_capture(context)
        if why is None and not cls.poll_idle(context):
            return False
        why = why or why_not(context)
        if why:
            cls.poll_message_set(why[:250])
            return False
        return True

    def _state(self, context):
        return getattr(context.scene, self.state_name)

    def execute(self, context):  # background mode, or called with EXEC_DEFAULT: run to completion
        job = self.make_job(context, echo=True)
        if job is None:
            return {"CANCELLED"}
        state = self._state(context)
        state.running, state.progress, state.progress_text = True, 0.0, self.start_text(job)
        try:
            job.run()
        finally:
            state.running = False
        kind, rest = "error", ["no result"]
        while not job.events.empty():
            event = job.events.get()
            if event[0] == "progress":
                self.on_progress(state, job, *event[1:])
            else:
                kind, *rest = event
        return self._ended(context, job, kind, rest)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        job = self.make_job(context, echo=False)
        if job is None:
            return {"CANCELLED"}
        state = self._state(context)
        state.running, state.progress, state.progress_text = True, 0.0, self.start_text(job)
        self._job, self._shown_second = job, -1
        self.jobs.active = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0.0, 1.0)
        wm.modal_handler_add(self)
        job.thread.start()
        self._status(context, state.progress_text)
        return {"RUNNING_MODAL"}

    def _status(self, context, text):
        with contextlib.suppress(AttributeError, TypeError):
            context.workspace.status_text_set(f"{self.status_prefix}: {text}  (Esc to cancel)")

    def _end(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        with contextlib.suppress(AttributeError, TypeError):
            context.workspace.status_text_set(None)
        self.jobs.active = None
        self._state(context).running = False
        self.redraw(context)

    def _cancel(self, context) -> set:
        job = self._job
        job.cancel.set()
        self._end(context)
        self.jobs.stop(job)
        self._state(context).progress_text = self.cancelled_text
        self.report({"WARNING"}, self.cancelled_report)
        return {"CANCELLED"}

    def _ended(self, context, job, kind, rest, modal: bool = False) -> set:
        """The operator's result for the job's last event (done, cancelled or error)."""
        state = self._state(context)
        noun = self.noun[0].upper() + self.noun[1:]
        if kind == "done":
            if not modal:
                return self.finish(context, job, *rest)
            try:
                return self.finish(context, job, *rest)
            except (FaceLightError, OSError) as err:
                self.report({"ERROR"}, f"{noun} finished but could not be applied: {err}")
                return {"CANCELLED"}
        if kind == "cancelled":
            state.progress_text = self.cancelled_text
            self.report({"WARNING"}, self.cancelled_report)
            return {"CANCELLED"}
        message = rest[0] if rest else kind
        state.progress_text = "failed"
        self.report({"ERROR"}, f"{noun} failed: {one_line(message) if self.one_line_errors else message}")
        return {"CANCELLED"}

    def modal(self, context, event):
        job, state = self._job, self._state(context)
        if (event.type == "ESC" and event.value == "PRESS") or job.cancel.is_set():
            return self._cancel(context)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        changed = False
        while True:
            try:
                kind, *rest = job.events.get_nowait()
            except queue.Empty:
                break
            if kind == "progress":
                self.on_progress(state, job, *rest)
                changed = True
                continue
            self._end(context)
            return self._ended(context, job, kind, rest, modal=True)
        elapsed = job.elapsed
        if changed or int(elapsed) != self._shown_second:  # the panel only when something changed
            self._shown_second = int(elapsed)
            context.window_manager.progress_update(state.progress)
            self._status(context, self.status(state, elapsed))
            self.redraw(context)
        return {"PASS_THROUGH"}
