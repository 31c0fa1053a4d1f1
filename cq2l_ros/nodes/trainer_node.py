"""trainer_node: CQ2L from bags (at start) and the live cq2l/transitions topic.

Updates run in short time slices on a timer, so the single-threaded executor keeps serving
the subscription between slices. Every ``publish_every`` updates the model goes out on
``cq2l/policy_model`` (transient_local); every ``checkpoint_every`` updates, and on shutdown,
a checkpoint is written atomically (a failed write is counted, logged and survived). At
``max_updates`` training stops with a last model and checkpoint; the node then keeps serving that
model on ``cq2l/policy_model`` (transient_local: a policy that starts later still gets it) until
stopped, or with ``exit_when_done`` exits (code 0) once ``exit_wait_subscribers`` subscribers of
the model are matched (waiting at most ``exit_wait_timeout`` seconds: a policy started a little
later still gets the final model) and every matched subscriber has acknowledged it (waiting at
most ``EXIT_ACK_TIMEOUT`` seconds);
``resume`` continues from it (optimiser state included): learner parameters that differ from
the checkpoint's config are applied and logged, a linear schedule is re-planned to end at
``max_updates``, and settings fixed at the start (encoding, layers, seed, ...) are refused.
The learner's parameters, their defaults and ranges come from ``LearnerConfig``.

Deployment gate (``deploy_gate``, on by default): a share of the data is held out of training
(``holdout_fraction`` of the bags' episodes, as ``protocol.holdout_split`` chooses them, and
one live message in ``1 / holdout_fraction``), and a new model is published only when its
offline score on those transitions (``gate_criterion``, ``selection.DeploymentGate``) is not
worse than the served model's by more than ``gate_tolerance``; refusals are counted in
``/diagnostics``.

Live parameters (``ros2 param set``): ``publish_every``, ``checkpoint_every``,
``min_transitions``, the update slices, ``warn_throttle`` and the gate's three; the others are
read-only (``trainer_node --help`` lists them).
"""

from __future__ import annotations

import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import Float32MultiArray, String

from cq2l_ros import protocol
from cq2l_ros.checkpoint import Checkpoint, CheckpointError
from cq2l_ros.data.bags import BagError, read_bags
from cq2l_ros.data.codec import CodecError, LayoutError, check_rows, decode_message
from cq2l_ros.data.dataset import ReplayBuffer
from cq2l_ros.envs import ENVS
from cq2l_ros.fileio import remove_stale_temporaries
from cq2l_ros.learners import (
    PRESETS,
    DivergenceError,
    Learner,
    LearnerConfig,
    make_config,
    settings,
    task_settings,
)
from cq2l_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    MODEL_QOS,
    MODEL_TOPIC,
    TRANSITIONS_QOS,
    TRANSITIONS_TOPIC,
    WARN_THROTTLE,
    Param,
    ThrottledLog,
    declare_parameters,
    diagnostic_array,
    run,
)
from cq2l_ros.selection import CRITERIA, DeploymentGate
from cq2l_ros.task import MAX_ACTIONS, MAX_OBS_DIM, TaskError, TaskSpec, resolve_task

CHECKPOINT_NAME = "checkpoint.json"
#: Held-out transitions kept for the deployment gate (the newest; bounds the cost of a score).
HELD_OUT_CAPACITY = 5000
#: ROS parameters cannot be null: this value of an integer setting means ``None`` (n_layers: the environment's).
UNSET_INT = 0
#: Largest dataset: the ring grows as data comes (about 1 GB of CartPole rows at this size).
MAX_CAPACITY = 10_000_000
#: Largest count of updates (a run's length, or the period of publishing and checkpointing).
MAX_UPDATES = 10**9
#: Longest slice of updates: the executor serves nothing else meanwhile (parameter calls,
#: transitions, diagnostics), so a slice must end well within a service call's timeout.
MAX_UPDATE_SLICE = 1.0
#: Seconds exit_when_done waits for the matched subscribers to acknowledge the last model.
EXIT_ACK_TIMEOUT = 5.0


def learner_setting_params(base: LearnerConfig) -> tuple[Param, ...]:
    """One read-only parameter per ``LearnerConfig`` setting: description, range and choices
    from its field, default from ``base`` (the preset's, or on resume the checkpoint's).
    """
    specs = []
    for setting in settings():
        default = getattr(base, setting.name)
        description = setting.help
        minimum = setting.minimum
        if setting.default is None:
            default = UNSET_INT if default is None else default
            description += f" ({UNSET_INT}: unset)"
            minimum = min(minimum, UNSET_INT) if minimum is not None else None
        specs.append(Param(setting.name, setting.kind(default), description, minimum=minimum,
                           maximum=setting.maximum, choices=tuple(setting.choices or ())))
    return tuple(specs)


def declare_learner_settings(node: Node, base: LearnerConfig) -> dict:
    """Declare the ``learner_setting_params(base)`` and return the values as config overrides."""
    values = declare_parameters(node, learner_setting_params(base))
    unset = {s.name for s in settings() if s.default is None}
    return {name: None if name in unset and value == UNSET_INT else value for name, value in values.items()}


def _gate_changed(node: TrainerNode, _value: object) -> None:
    node.configure_gate()


#: The trainer's own parameters (the learner's follow: ``learner_setting_params``).
TRAINER_PARAMETERS = (
    Param("env_id", LearnerConfig.env_id, f"gym task (preset): one of {', '.join(ENVS)}; used when task_file, "
          "obs_dim/n_actions and the bags' metadata name no task"),
    Param("task_file", "", "task file (YAML, see cq2l_ros/task.py) of a task of your own ('' = none)"),
    Param("obs_dim", UNSET_INT, f"observation length of a task without a task file, with n_actions ({UNSET_INT}: unset)",
          minimum=0, maximum=MAX_OBS_DIM),
    Param("n_actions", UNSET_INT, f"number of actions of a task without a task file, with obs_dim ({UNSET_INT}: unset)",
          minimum=0, maximum=MAX_ACTIONS),
    Param("bags", [], "rosbag2 bags (folders or .mcap/.db3 files) loaded at start"),
    Param("subscribe", True, "also take transitions from cq2l/transitions", attribute="subscribe"),
    Param("capacity", 1_000_000, "dataset capacity (oldest dropped beyond)", minimum=1, maximum=MAX_CAPACITY),
    Param("min_transitions", 1000, "transitions needed before training", minimum=1, maximum=MAX_CAPACITY, live=True,
          attribute="min_transitions"),
    Param("max_updates", 0, "stop training after this many updates (0: never); a linear lr_schedule ends here",
          minimum=0, maximum=MAX_UPDATES, attribute="max_updates"),
    Param("exit_when_done", False, "exit (code 0) when max_updates is reached, after the last model and checkpoint "
          "are out (false: keep serving the last model on cq2l/policy_model until stopped)",
          attribute="exit_when_done"),
    Param("exit_wait_subscribers", 1, "with exit_when_done: subscribers of cq2l/policy_model to wait for before "
          "exiting, so a policy started a little later still gets the final model (0: do not wait)",
          minimum=0, maximum=1000, attribute="exit_wait_subscribers"),
    Param("exit_wait_timeout", 30.0, "with exit_when_done: seconds to wait for exit_wait_subscribers; the node "
          "exits after that even if fewer came (logged)", minimum=0.0, maximum=86400.0,
          attribute="exit_wait_timeout"),
    Param("publish_every", 1000, "updates between model messages", minimum=1, maximum=MAX_UPDATES, live=True,
          attribute="publish_every"),
    Param("checkpoint_dir", "", "folder for checkpoint.json ('' = no checkpoints)"),
    Param("checkpoint_every", 1000, "updates between checkpoints", minimum=1, maximum=MAX_UPDATES, live=True,
          attribute="checkpoint_every"),
    Param("resume", False, "continue from checkpoint_dir/checkpoint.json if present; "
          "learner parameters set now are applied and logged"),
    Param("update_slice", 0.002, "seconds of updates per timer tick (one message is taken between ticks)",
          minimum=0.0005, maximum=MAX_UPDATE_SLICE, live=True, attribute="slice_s"),
    Param("idle_update_slice", 0.02, "seconds of updates per tick while no transitions arrive", minimum=0.0005,
          maximum=MAX_UPDATE_SLICE, live=True, attribute="idle_slice_s"),
    Param("diagnostics_period", 1.0, "seconds between /diagnostics messages", minimum=0.05, maximum=3600.0),
    WARN_THROTTLE,
    # Off by default: the cheap TD criterion ranked a run's checkpoints in reverse order of their
    # returns, and gated on it the demo kept serving its 1,000-update model (README, deployment gate).
    Param("deploy_gate", False, "publish a model only if its offline score on held-out transitions is not worse "
          "than the served model's (holds data out of training; switched on at run time, it holds out live "
          "messages from then on)", live=True, attribute="deploy_gate", on_change=_gate_changed),
    Param("gate_criterion", "fqe", "offline criterion of the gate: fqe (fitted Q evaluation, about a second "
          "per model) or td (held-out TD error, cheap, poorly correlated with return); a change rescores the "
          "served model", choices=tuple(CRITERIA), live=True, attribute="gate_criterion", on_change=_gate_changed),
    Param("gate_tolerance", 0.0, "how much worse than the served model's a score may be and still pass the gate",
          minimum=0.0, maximum=1e9, live=True, attribute="gate_tolerance", on_change=_gate_changed),
    Param("holdout_fraction", protocol.HOLDOUT_FRACTION, "share of the data held out of training for the gate "
          "(bag episodes; every n-th live message)", minimum=0.01, maximum=0.5),
)
#: Declared once a checkpoint to resume from is read: its learner is the default then.
LEARNER_PARAMETER = Param("learner", "cq2l", f"learner: one of {', '.join(PRESETS)}")


class TrainerNode(Node):
    """Owns one learner and one bounded dataset."""

    #: Every parameter, for ``--help`` (the learner's with the cq2l preset's defaults).
    PARAMETERS = (*TRAINER_PARAMETERS, LEARNER_PARAMETER, *learner_setting_params(make_config("cq2l")))

    def __init__(self, **kwargs) -> None:
        super().__init__("trainer_node", **kwargs)
        #: Repeated warnings and errors, at most one per kind per ``warn_throttle``.
        self.log = ThrottledLog(self.get_logger(), lambda: self.warn_period)
        values = declare_parameters(self, TRAINER_PARAMETERS)
        env_id, bags, capacity, ckpt_dir = values["env_id"], values["bags"], values["capacity"], values["checkpoint_dir"]
        resume, period, holdout_fraction = values["resume"], values["diagnostics_period"], values["holdout_fraction"]

        if self.exit_when_done and not self.max_updates:
            raise ValueError("parameter exit_when_done: needs max_updates > 0 (training never ends otherwise)")
        self.done = Future()  # completed at max_updates with exit_when_done: run() then returns
        given = self._given_task(values)
        bag_contents = None
        if bags:  # read before the task is settled: their metadata may name it
            try:
                bag_contents = read_bags(bags, given.obs_dim if given else None, given.n_actions if given else None)
            except BagError as err:
                raise ValueError(f"parameter bags: {err}") from None
        self.task = given or self._data_task(values, bag_contents.metadata if bag_contents is not None else None)
        env_id = self.task.name
        self.checkpoint_path = Path(ckpt_dir) / CHECKPOINT_NAME if ckpt_dir else None
        self.checkpoint_write_failures = 0
        self.checkpoint_error = ""  # why the last checkpoint write failed ("" if it did not)
        if self.checkpoint_path is not None:
            removed = remove_stale_temporaries(self.checkpoint_path)
            if removed:
                self.get_logger().info(f"removed {removed} stale temporary file(s) of {self.checkpoint_path}")
        saved = None
        if resume and self.checkpoint_path is not None and self.checkpoint_path.exists():
            try:
                saved = Checkpoint.load(self.checkpoint_path)
            except CheckpointError as err:
                raise ValueError(f"cannot resume from {self.checkpoint_path}: {err}") from None
        saved_learner = saved.metadata.get("learner") if saved is not None else None
        self.learner_name = declare_parameters(self, (LEARNER_PARAMETER,),
                                               {"learner": saved_learner or "cq2l"})["learner"]
        if self.learner_name not in PRESETS:
            raise ValueError(f"parameter learner: unknown learner {self.learner_name!r}; known: {', '.join(PRESETS)}")
        if saved_learner and self.learner_name != saved_learner:
            raise ValueError(f"cannot resume: {self.checkpoint_path} was trained as {saved_learner}, not {self.learner_name}")
        if saved is None:
            base = make_config(self.learner_name, **task_settings(self.task))
        else:
            state = saved.training_state or {}
            try:
                base = LearnerConfig.from_dict(state["config"])
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"cannot resume from {self.checkpoint_path}: no usable learner config ({err})") from None
        overrides = declare_learner_settings(self, base)
        self.changed_on_resume: list[str] = []
        overrides["schedule_steps"] = self.max_updates
        self.learner = self._make_learner(env_id, saved, overrides)
        cfg = self.learner.config
        if cfg.lr_schedule == "linear" and not cfg.schedule_steps:
            self.get_logger().info("lr_schedule linear needs max_updates > 0 to end; learning rates stay constant")
        self.gate: DeploymentGate | None = None
        self.configure_gate()
        self.held_out = ReplayBuffer(self.task.obs_dim, HELD_OUT_CAPACITY)
        self.held_out_every = max(2, round(1.0 / holdout_fraction))  # live messages: one in this many held out
        self.holdout_fraction = holdout_fraction
        self.dataset = ReplayBuffer(self.task.obs_dim, capacity)
        self.bag_rows = 0
        if bag_contents is not None:
            contents = bag_contents
            try:
                check_rows(contents.transitions.to_rows(float), self.task.obs_dim, self.task.n_actions)
            except CodecError as err:
                raise ValueError(f"parameter bags: {bags[0]}: the data does not fit the task {self.task.name}: "
                                 f"{err}") from None
            self._add_bag_data(contents.transitions)
            self.bag_rows = len(contents.transitions)
            self.get_logger().info(f"loaded {self.bag_rows} transitions from {len(bags)} bag(s)")

        self.messages_received = 0
        self.rows_received = 0
        self.rejected = 0
        self.reject_reasons: dict[str, int] = {}
        self.finished = False
        self.divergence = ""  # why training stopped early ("" while it has not)
        self.last_saved = self.last_attempt = self.learner.updates
        self._window = {"updates": 0, "time": time.perf_counter(), "td": 0.0, "gap": 0.0, "q": 0.0}
        self.last_stats = {"td_loss": float("nan"), "conservative_gap": float("nan"), "mean_q": float("nan")}
        self._messages_at_last_slice = 0

        self.model_pub = self.create_publisher(String, MODEL_TOPIC, MODEL_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        if self.subscribe:
            self.create_subscription(Float32MultiArray, TRANSITIONS_TOPIC, self.on_transitions, TRANSITIONS_QOS, raw=True)
        self.create_timer(0.001, self.train_slice)
        self.create_timer(period, self.publish_diagnostics)
        if self.learner.updates:
            self.publish_model()
        self.get_logger().info(
            f"trainer ready: {self.learner_name} on {env_id}, {len(self.dataset)} transitions, "
            f"{self.learner.updates} updates so far, max_updates={self.max_updates or 'none'}"
        )

    @staticmethod
    def _given_task(values: dict) -> TaskSpec | None:
        """The task of ``task_file`` or ``obs_dim``/``n_actions`` (``None`` if neither is given)."""
        obs_dim, n_actions = values["obs_dim"] or None, values["n_actions"] or None
        if (obs_dim is None) != (n_actions is None):
            raise ValueError("parameters obs_dim and n_actions: give both (or a task_file)")
        if values["task_file"] and obs_dim is not None:
            raise ValueError("parameters task_file and obs_dim/n_actions: give one of them")
        try:
            if values["task_file"]:
                return TaskSpec.from_yaml(values["task_file"])
            return resolve_task(obs_dim=obs_dim, n_actions=n_actions) if obs_dim is not None else None
        except TaskError as err:
            raise ValueError(f"parameter {'task_file' if values['task_file'] else 'obs_dim'}: {err}") from None

    @staticmethod
    def _data_task(values: dict, metadata: dict | None) -> TaskSpec:
        """The task the bags' ``metadata`` names, else the preset ``env_id``; an ``env_id`` other
        than the default that disagrees with the bags is a ``ValueError``.
        """
        env_id = values["env_id"]
        try:
            task = resolve_task(metadata=metadata, source="bags") if metadata else None
        except TaskError:
            task = None  # a foreign bag: the preset env_id, if its rows fit
        if task is not None:
            if env_id not in (LearnerConfig.env_id, task.name):
                raise ValueError(f"parameter env_id {env_id!r} disagrees with the bags' task {task.name!r}; "
                                 "leave env_id unset or give a task_file")
            return task
        if env_id not in ENVS:
            raise ValueError(f"parameter env_id: unknown environment {env_id!r}; known: {', '.join(ENVS)} "
                             "(or give task_file, or obs_dim and n_actions)")
        return resolve_task(env_id=env_id)

    def configure_gate(self) -> None:
        """The deployment gate as ``deploy_gate``, ``gate_criterion`` and ``gate_tolerance`` say
        (at start and on a live change); a gate kept on keeps its served model and refusals.
        """
        old = self.gate
        self.gate = (DeploymentGate(self.gate_criterion, self.learner.config.gamma, self.gate_tolerance)
                     if self.deploy_gate else None)
        if old is not None and self.gate is not None:
            self.gate.served, self.gate.refusals = old.served, old.refusals  # scored again on the next model

    def _make_learner(self, env_id: str, saved: Checkpoint | None, overrides: dict) -> Learner:
        if saved is None:
            try:
                return Learner(make_config(self.learner_name, **{**overrides, **task_settings(self.task,
                                                                                             overrides.get("encoding"))}))
            except ValueError as err:
                raise ValueError(f"learner parameters: {err}") from None
        try:
            learner, changes = Learner.resume(saved, overrides)
        except (CheckpointError, ValueError, KeyError) as err:
            raise ValueError(f"cannot resume from {self.checkpoint_path}: {err}") from None
        trained = learner.config.task_spec()
        if (trained.name, trained.obs_dim, trained.n_actions) != (env_id, self.task.obs_dim, self.task.n_actions):
            raise ValueError(f"cannot resume: {self.checkpoint_path} is for {trained.name}, not {env_id}")
        self.get_logger().info(f"resumed from {self.checkpoint_path} at {learner.updates} updates")
        for change in changes:
            self.get_logger().info(f"resume: {change}")
        self.changed_on_resume = changes
        return learner

    # ---- data --------------------------------------------------------------------------

    def _add_bag_data(self, transitions) -> None:
        """Bag transitions into the dataset, the protocol's held-out episodes apart when gated."""
        if self.gate is not None and len(transitions.episode_bounds()) >= 2:
            transitions, held_out = protocol.holdout_split(transitions, self.holdout_fraction)
            self.held_out.add(held_out)
        self.dataset.add(transitions)

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected += 1
        self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        self.log.warning(f"rejected {reason}", f"transitions message rejected ({reason}): {detail}")

    def on_transitions(self, raw: bytes) -> None:
        """Validate one message (N >= 1 rows) and add it to the dataset."""
        self.messages_received += 1
        try:
            rows = decode_message(raw, self.task.obs_dim, self.task.n_actions)
        except CodecError as err:
            self._reject("layout" if isinstance(err, LayoutError) else "values", str(err))
            return
        if self.gate is not None and self.messages_received % self.held_out_every == 0:
            self.held_out.add_rows(rows)
        else:
            self.dataset.add_rows(rows)
        self.rows_received += rows.shape[0]

    # ---- training ----------------------------------------------------------------------

    def train_slice(self) -> None:
        """Updates for up to ``update_slice`` seconds, then back to the executor."""
        if self.finished or len(self.dataset) < self.min_transitions:
            return
        if self.learner.updates == 0:  # the task's input scale from the data, lambda_init "data"
            self.learner.init_from_data(self.dataset.transitions().obs)
        start = time.perf_counter()
        learner, batch_size, w = self.learner, self.learner.config.batch_size, self._window
        # Short slices while messages arrive (one is taken between two slices), long ones
        # when the topic is quiet (less executor overhead per update).
        streaming = self.messages_received != self._messages_at_last_slice
        self._messages_at_last_slice = self.messages_received
        budget = self.slice_s if streaming else self.idle_slice_s
        while time.perf_counter() - start < budget:
            try:
                stats = learner.update(self.dataset.sample(learner.rng, batch_size))
                w["updates"] += 1
                w["td"] += stats.td_loss
                w["gap"] += stats.conservative_gap
                w["q"] += stats.mean_q
                if learner.updates % self.publish_every == 0:
                    self.publish_model()
                if self.checkpoint_path is not None and learner.updates % self.checkpoint_every == 0:
                    self.save_checkpoint()
            except DivergenceError as err:  # the node stays up: diagnostics and the model served go on
                self.finished = True
                self.divergence = str(err)
                self.get_logger().error(f"{err}; training stopped, the last checkpoint written is kept")
                break
            if self.max_updates and learner.updates >= self.max_updates:
                self.finish()
                break

    def finish(self) -> None:
        """Stop training: last model and checkpoint out, then keep serving diagnostics."""
        self.finished = True
        self.publish_model()
        if self.learner.updates != self.last_attempt:  # not just written (or just failed) in this slice
            self.save_checkpoint()
        if not self.exit_when_done:
            self.get_logger().info(f"training finished: {self.learner.updates} updates; serving the last model on "
                                   f"{MODEL_TOPIC} until stopped")
            return
        # Polled on a timer, not in a loop here: the executor keeps serving diagnostics meanwhile.
        self._exit_deadline = time.monotonic() + self.exit_wait_timeout
        self._exit_timer = self.create_timer(0.05, self._exit_when_subscribed)
        self._exit_when_subscribed()

    def _exit_when_subscribed(self) -> None:
        """Completes ``done`` once ``exit_wait_subscribers`` subscribers of the model are matched
        (or ``exit_wait_timeout`` passed) and the matched ones acknowledged the last model.
        """
        if self.done.done():
            return
        matched = self.model_pub.get_subscription_count()
        if matched < self.exit_wait_subscribers and time.monotonic() < self._exit_deadline:
            return
        self._exit_timer.cancel()
        acked = self.model_pub.wait_for_all_acked(Duration(seconds=EXIT_ACK_TIMEOUT))
        missing = (f"; only {matched} of {self.exit_wait_subscribers} subscriber(s) of {MODEL_TOPIC} came in "
                   f"{self.exit_wait_timeout:g}s" if matched < self.exit_wait_subscribers else "")
        self.get_logger().info(f"training finished: {self.learner.updates} updates; exiting (exit_when_done)"
                               + missing + ("" if acked else f"; a subscriber did not acknowledge the last model in "
                                            f"{EXIT_ACK_TIMEOUT:g}s"))
        self.done.set_result(self.learner.updates)

    def publish_model(self) -> bool:
        """The current policy on cq2l/policy_model (no optimiser state), unless the deployment
        gate finds it worse than the one being served; whether it was published.
        """
        checkpoint = self.learner.checkpoint(self._metadata(), include_training_state=False)
        gate = self.gate
        if gate is not None and not gate.consider(checkpoint, self.held_out.transitions(), self.held_out.total_added):
            self.log.info("gate", f"deployment gate: the model at {self.learner.updates} updates scores worse on "
                          f"held-out data ({gate.criterion}) than the one served (at "
                          f"{gate.served.metadata.get('updates')} updates); not published")
            return False
        self.model_pub.publish(String(data=checkpoint.to_json(include_training_state=False)))
        return True

    def save_checkpoint(self) -> bool:
        """Atomic checkpoint with optimiser state (if a checkpoint_dir is set); whether it was written.

        A write that fails (disk full, read-only folder) leaves the previous checkpoint file as
        it was; it is counted and logged, and training goes on (the next write retries).
        """
        if self.checkpoint_path is None:
            return False
        self.last_attempt = self.learner.updates
        try:
            self.learner.checkpoint(self._metadata()).save(self.checkpoint_path)
        except DivergenceError:  # non-finite numbers: never written over the last finite checkpoint
            if not self.divergence:
                raise
            return False
        except OSError as err:
            self.checkpoint_write_failures += 1
            self.checkpoint_error = err.strerror or str(err)
            self.log.error("checkpoint write",
                           f"cannot write {self.checkpoint_path} at {self.learner.updates} updates "
                           f"({self.checkpoint_error}); training goes on, the previous checkpoint file is kept "
                           f"({self.checkpoint_write_failures} failed write(s) so far)")
            return False
        self.checkpoint_error = ""
        self.last_saved = self.learner.updates
        return True

    def _metadata(self) -> dict:
        return {"learner": self.learner_name, "dataset_rows": len(self.dataset), "bag_rows": self.bag_rows,
                "topic_rows": self.rows_received}

    def on_shutdown(self) -> None:
        """A final checkpoint, unless nothing changed since the last one."""
        if self.checkpoint_path is not None and self.learner.updates != self.last_saved and self.save_checkpoint():
            self.get_logger().info(f"final checkpoint at {self.learner.updates} updates")

    def publish_diagnostics(self) -> None:
        """Training and ingest figures at ~1 Hz."""
        w, now = self._window, time.perf_counter()
        rate = w["updates"] / max(1e-9, now - w["time"])
        if w["updates"]:
            self.last_stats = {"td_loss": w["td"] / w["updates"], "conservative_gap": w["gap"] / w["updates"],
                               "mean_q": w["q"] / w["updates"]}
        self._window = {"updates": 0, "time": now, "td": 0.0, "gap": 0.0, "q": 0.0}
        if self.divergence:
            state, level = f"stopped: {self.divergence}", DiagnosticStatus.ERROR
        elif self.finished:
            state, level = "finished", DiagnosticStatus.OK
        elif len(self.dataset) < self.min_transitions:
            state, level = f"waiting for data ({len(self.dataset)}/{self.min_transitions})", DiagnosticStatus.WARN
        else:
            state, level = "training", DiagnosticStatus.OK
        if self.checkpoint_error:
            state, level = f"{state}; checkpoint write failing: {self.checkpoint_error}", DiagnosticStatus.WARN
        values = {
            "updates": self.learner.updates, "updates_per_s": rate, "dataset_size": len(self.dataset),
            "messages_received": self.messages_received, "rows_received": self.rows_received,
            "rejected_messages": self.rejected, "checkpoint_write_failures": self.checkpoint_write_failures,
            **self.last_stats,
        }
        if self.gate is not None:
            served = self.gate.served
            values.update({"held_out_size": len(self.held_out), "gate_refusals": self.gate.refusals,
                           "served_updates": served.metadata.get("updates") if served is not None else "none",
                           "served_score": self.gate.served_score if self.gate.served_score is not None else "none"})
        values.update({f"rejected_{k}": v for k, v in self.reject_reasons.items()})
        self.diag_pub.publish(diagnostic_array(self, f"{self.get_name()}: trainer", values, level, state))


def main(args: list[str] | None = None) -> int:
    """Console script ``trainer_node``."""
    return run(TrainerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
