"""The configurations of ``vitreo train`` (light: the command line reads its options from them; each run
saves its own as ``config.json`` in the run folder)."""

from __future__ import annotations

from dataclasses import dataclass, field

from vitreo.envs import DEFAULT_ENV_ID
from vitreo.options import option

_OUT = "run folder, e.g. runs/NAME"
# the environments' observation sets (vitreo.envs.base.OBS_SETS; repeated here so that this module stays light)
_OBS_SETS = ("privileged", "sensors")
_OBS_SET_HELP = ("what the state holds: privileged (the simulator's truth: tip, RCM error, eye rotation) or "
                 "sensors (encoders, the robot's kinematic model, the microscope's goal, a force-sensing "
                 "instrument; iORBIS and TUM reach)")
_SEED = "seed of the run (weights, data order, environments)"


LOSSES = ("mse", "huber")
LOSS_HELP = "bc, dagger: the action loss, mse (default) or huber"
IMAGE_AUX = ("hidden", "goal", "view")  # BCConfig.image_aux
IMAGE_FEED = ("features", "detached", "estimate", "handover")  # BCConfig.image_feed
FINE_INPUT_CHOICES = ("none", "task")  # BCConfig.fine_inputs, DAggerConfig.fine_inputs


@dataclass
class BCConfig:
    dataset: str = option("", "LeRobotDataset folder of demonstrations")
    out: str = option("runs/bc", _OUT)
    steps: int = option(3000, "gradient steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    batch_size: int = option(256, "samples per gradient step", minimum=1)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    chunk: int = 8
    hidden: int = 256
    layers: int = 3
    n_action_steps: int = 1
    # The smallest action standard deviation the loss normalizes by, in full-scale units (the actions are in
    # [-1, 1]). 1e-3 keeps an axis the demonstrations never move from dividing by zero, but also weighs an
    # error of 0.001 on it like one of a full standard deviation on an axis that moves: see
    # DAggerConfig.action_std_floor for where that matters.
    action_std_floor: float = option(1e-3, "bc, dagger: the smallest action standard deviation the loss "
                                     "normalizes by (full-scale units)", minimum=1e-6)
    # The loss on the normalized actions: "mse" (the mean square; BC's default, the behaviour before the
    # option) or "huber" (torch's smooth L1 with the quadratic zone |error| < vitreo.train.bc.HUBER_BETA:
    # squares the small errors of the final approach, grows only linearly in the few large ones where nearby
    # labels conflict). See DAggerConfig.loss for what it measured.
    loss: str = option("mse", LOSS_HELP, choices=LOSSES)
    # Leave the state's velocity entries (names with "_vel_" or "_angvel_") out of the network's input. Off by
    # default (the behaviour before the option). With them in, the policy can copy the previous command — the servos
    # track it, so the measured joint velocity predicts the expert's next action — and it then comes to rest
    # short of the goal, where the velocity, and so its command, is zero ("copycat" causal confusion: de Haan
    # et al. 2019, Wen et al. 2020). Measured here (iORBIS reach, 49 visible-region demos, chunk 1,
    # 1500 steps, 30 seeds): success 0.80 with them, 1.00 without.
    drop_velocities: bool = option(False, "leave the state's velocity entries out of the policy's input")
    # What of the state the network sees. "all" (default); "robot": only what the robot itself measures
    # (joint / actuator / stage / platform positions and velocities), none of the task's entries (tip, goal,
    # goal - tip, RCM error, eye rotation: see state_input_mask) -- for a policy that must find the target in
    # the microscope image (issue #14's pixel row: image + joint state, no goal coordinates).
    state_input: str = option("all", "state entries the policy sees: all, or robot (no tip / goal / RCM / eye "
                              "entries; for image policies)", choices=("all", "robot"))
    # The CNN over the microscope image (datasets recorded with --obs pixels): "avgpool" (default; features
    # averaged over the image, so positions are only implicit) or "keypoints" (spatial soft-argmax: expected
    # image positions of learned features, Levine et al. 2016), for targets a few pixels wide.
    image_encoder: str = option("avgpool", "CNN over the microscope image: avgpool or keypoints",
                                choices=("avgpool", "keypoints"))
    # With --state-input robot and an image: weight of an auxiliary loss, training only, in which a small head
    # predicts the hidden task entries (tip, goal, goal - tip, RCM error, eye rotation; normalized) from the
    # image features, so that the encoder is told directly where the target is rather than only through the
    # actions' error. 0: no auxiliary loss. Chosen: 1 (the two losses are both mean squares of normalized
    # quantities). Measured here (iORBIS reach, 100 visible-region pixel demos, keypoints, batch 64): without
    # it the action loss stayed at 0.10-0.46 over steps 100-800 (see README).
    image_aux_weight: float = option(1.0, "weight of the image's auxiliary hidden-state loss", minimum=0.0)
    # Which hidden entries that auxiliary head predicts: "hidden" (every entry --state-input robot hides) or
    # "goal" (only the target's position as the microscope sees it, the ``goal_*`` entries: what the marker in
    # the image shows). The other hidden entries include ones no image shows (the RCM error vector, of
    # hundredths of a millimetre, the eye's rotation), terms of the loss that the image cannot reduce.
    # Measured here (a goal-from-image probe: the keypoint encoder and a head alone, 40 expert episodes' frames,
    # 2000 steps, 10 held-out episodes): median goal error 0.29 mm with "goal", 0.42 mm with "hidden". In
    # pixel BC (100 visible-region demos, 4000 and 8000 steps) "goal" did not reach more targets (0/30 both,
    # against 1/30 for "hidden"; README), so the default stays "hidden".
    # "view": the entries an image shows, the tip, the goal and goal - tip (names beginning tip / goal).
    image_aux: str = option("hidden", "what the image's auxiliary head predicts: hidden (every hidden state "
                            "entry), goal (the goal_* entries) or view (tip_*, goal_* and tip_to_goal_*)",
                            choices=IMAGE_AUX)
    # How the image reaches the policy's MLP. "features" (default, as before): the encoder's features beside
    # the state, the encoder trained by the action loss and the auxiliary one together. "estimate": the MLP
    # "detached": the features beside the state, but the encoder trained by the auxiliary loss alone (the
    # action loss trains the MLP only). "estimate": the MLP
    # sees the state with the auxiliary head's estimate of the entries it predicts (image_aux) in their place
    # (the others --state-input robot hides stay hidden), i.e. a state policy steered by a perception module;
    # trained on the true entries (teacher forcing), the encoder by the auxiliary loss alone. Measured (the
    # pixel row of issue #14, README): in "features" the action loss's gradient held the shared encoder back
    # (its goal error 0.9 mm where the encoder trained alone reached 0.16 mm on held-out episodes); with the
    # zoom view, "estimate" and "detached" reached 0 of 20 targets each (the head's goal - tip estimate 0.9-3.3
    # mm off near the end), so the default stays "features".
    # "handover": not a BCNet but the modular policy of vitreo.policies.handover (a controller trained on the
    # true entries, three keypoint heads on the wide and zoom views, the hand-over between them; trained by
    # vitreo.train.handover; README issue #14 point 6), the one that reached the pixel row's targets.
    image_feed: str = option("features", "how the image reaches the policy: features (the encoder's features "
                             "beside the state), detached (the same, the encoder trained by the auxiliary loss "
                             "alone), estimate (the auxiliary head's estimate of the hidden entries in their "
                             "place) or handover (the modular hand-over policy, iORBIS reach with the zoom view)",
                             choices=IMAGE_FEED)
    # Fine inputs beside the state: "none" (default, the behaviour before the option) or "task", the task's
    # FINE_INPUTS (vitreo.envs.base.VitreoEnv: a log-compressed offset of a coordinate from each fixed point it
    # must be brought to; the tool change has them, the other tasks none). The state's entries are normalized by
    # their spread over the data (the tool change's stage: tens of millimetres), so a network barely tells
    # 0.05 mm from zero there. Measured (README, issue #14): a DAgger learner stalled 0.2-1.3 mm before the
    # holder's seat without them, 0.02-0.13 mm with them.
    fine_inputs: str = option("none", "bc: fine inputs beside the state: none, or task (the task's FINE_INPUTS: "
                              "its holders' and home offsets on the tool change)", choices=FINE_INPUT_CHOICES)
    # Fine outputs: 0 (default, the behaviour before the option) or a scale s in full-scale action units; the
    # network then fits sign(a) log(1 + |a| / s) of each action entry a rather than a itself
    # (vitreo.policies.bc.compress_actions), so its error is a fraction of the action wherever |a| > s, not
    # a fraction of the actions' spread. A feedback label is proportional to what remains of a move, and a
    # policy comes to rest where its error on the label is as large as the label: with the actions themselves
    # the tool change's learner stalled 0.15-0.25 mm from the stage's home (README, issue #14), where the
    # label is 0.02 of full scale and the stage's actions spread over 0.3.
    fine_outputs: float = option(0.0, "bc: fit log-compressed actions, sign(a) log(1 + |a| / S), with this scale "
                                 "S (full-scale units; 0: the actions themselves)", minimum=0.0)
    save_every: int = 1000
    log_every: int = 100
    progress: bool = True
    # torch threads of the training loop (chosen: 1). The network is small (3 x 256 MLP, batch 256) and a
    # second thread on the 2-core machine only waits for the other one whenever anything else runs: measured
    # here under the load of one other process, 3.8 BC steps/s with torch's default of 2 threads against
    # 99 with 1 (see also DAggerConfig.torch_threads).
    torch_threads: int = 1


@dataclass
class LeRobotTrainConfig:
    policy: str = "act"
    dataset: str = option("", "LeRobotDataset folder of demonstrations")
    out: str = option("runs/act", _OUT)
    steps: int = option(1000, "training steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    batch_size: int = 8
    save_every: int = 500
    progress: bool = True
    extra_args: list[str] = field(default_factory=list)  # passed to lerobot-train as they are
    # fields of LeRobot's policy configuration (ACTConfig, DiffusionConfig), each "name=value", passed as
    # --policy.name=value: e.g. a smaller ACT for the CPU (LeRobot's default ACT has 40 M parameters; one
    # step at batch 8 took 3-5 s on one loaded CPU core here)
    policy_options: list[str] = option(default_factory=list, help="act, diffusion: a field of LeRobot's policy "
                                       "configuration as NAME=VALUE, e.g. dim_model=128 (repeatable)",
                                       flag="policy-option", repeat=True)
    # Which of the dataset's observation features the policy reads. "dataset" (default): all of them, as
    # lerobot-train infers them (observation.state, observation.environment_state, the microscope image).
    # "environment_state": observation.environment_state (goal, goal - tip, RCM error, eye rotation) and the
    # image if the dataset has one, not observation.state -- so none of the joint velocities, the copycat
    # cue that BCConfig.drop_velocities removes from our BC (the tip follows from goal and goal - tip, so
    # the reach's joint configuration is still determined on an RCM robot).
    input_features: str = option("dataset", "the observation features the policy reads: dataset (all of them) "
                                 "or environment_state (act only; not observation.state: no joint "
                                 "velocities)", choices=("dataset", "environment_state"))
    # lerobot-train's data-loading processes (its --num_workers). LeRobot's own reader (data_reader
    # "lerobot") copies the dataset's features on every query: 2.8 ms an ACT sample here, so at batch 32 a
    # CPU-sized ACT spent 66-79 ms loading against 26-32 ms updating per step in the training process, and
    # one loader process made it 1.69x faster on the idle 2-core machine (README); with the cached reader a
    # batch takes ~14 ms to read.
    # None: one per core beyond the training process's, at most 4 (LeRobot's default); 0: in it.
    # The batches are the same either way (the sampler runs in the training process; the samples of a
    # state or video dataset are not randomized when read), and so is the training (a test compares).
    # ACT's learning rate: "constant" (LeRobot's ACT preset: AdamW at optimizer_lr throughout) or "cosine"
    # (from optimizer_lr down to 1 % of it at --steps, after COSINE_WARMUP_STEPS; the preset's AdamW
    # otherwise). None: ACT_DEFAULT_LR_SCHEDULE; Diffusion keeps its preset (LeRobot's own cosine schedule).
    # Measured here (issue #14, README): CPU-sized ACT on DAgger's iORBIS aggregate covered 0.959 / 0.914 /
    # 0.867 of the grid over 3 training seeds with the cosine schedule (13,000 steps), 0.015-0.429 at the
    # constant rate (6,500 steps; its loss flat at ~0.04 from step 3,900, its fit within 0.05 mm of the goal
    # as coarse as the commands there: scripts/action_fit_by_distance.py); at the constant rate for the same
    # 13,000 steps, 0.278 with 188 retina contacts (loss flat at ~0.03 from step 9,000): the decay, not the
    # steps, made the difference.
    lr_schedule: str | None = option(None, "act: learning rate constant (LeRobot's preset) or cosine, down to 1 % "
                                     "at --steps (default: cosine; --resume: the run's own)",
                                     choices=("constant", "cosine"))
    data_workers: int | None = option(None, "act, diffusion: data-loading processes beside the training "
                                      "(default: one per core beyond the first, at most 4; 0: none)", minimum=0)
    # How lerobot-train reads a training sample: "cached" (default) runs LeRobot's training script through
    # vitreo.train.lerobot_entry, whose reader reads each non-video column once into memory and then indexes
    # it: the same samples, value for value (tests/train/test_lerobot_entry.py), without the per-query copy
    # of the dataset's Features that made LeRobot's reader 7.1 ms a sample here (0.55 ms cached: a
    # Diffusion step at batch 32 spent three quarters of its time reading; see that module). "lerobot":
    # LeRobot's reader as it is.
    data_reader: str = option("cached", "act, diffusion: cached (each column read once, the same samples) or "
                              "lerobot (LeRobot's reader as it is)", choices=("cached", "lerobot"))


# PPO's rollout, per environment (chosen, with its updates: see vitreo.train.sb3._new_model). SB3 trains whole
# rollouts, so a PPO run's environment steps are a multiple of PPO_ROLLOUT_STEPS x n_envs (a SAC run's of
# n_envs): --steps is rounded up to one, and the run says so (vitreo.train.sb3.steps_that_run)
PPO_ROLLOUT_STEPS = 256


@dataclass
class SB3Config:
    algo: str = "ppo"
    env_id: str = option(DEFAULT_ENV_ID, "environment id (see `vitreo envs`)", flag="env")
    out: str = option("runs/ppo", _OUT)
    steps: int = option(50_000, "environment steps", minimum=1)
    seed: int = option(0, _SEED, minimum=0)
    n_envs: int = 4
    residual: bool = option(False, "learn a residual on the analytic expert's action")
    obs_set: str = option("privileged", "ppo/sac/dagger: " + _OBS_SET_HELP, choices=_OBS_SETS)
    # the environment's action mode (None: its default), e.g. joint_stage on the iORBIS (the stage can move the RCM)
    action_mode: str | None = option(None, "ppo/sac/dagger: the environment's action mode (default: its own; "
                                     "which modes an environment has: its class docstring)",
                                     choices=("joint", "tip", "task", "joint_stage"))
    # PPO / SAC learning rate: "constant" (3e-4) or "linear" (from 3e-4 down to 0 at --steps); None: the
    # algorithm's default, DEFAULT_LR_SCHEDULE (a resumed run keeps its own). Measured here (issue #15, README):
    # with the constant rate PPO found the precise reach after ~1M steps and lost it again (training success
    # swinging 0.1-0.73 between 100k-step log rows; 0.335 success at 3M steps), with the linear one it reached
    # 200/200 at 2M steps -- so linear is PPO's default; SAC keeps the constant rate (linear not measured on it)
    lr_schedule: str | None = option(None, "ppo/sac: learning rate 3e-4 constant, or linear down to 0 at --steps "
                                     "(default: ppo linear, sac constant; --resume: the run's own)",
                                     choices=("constant", "linear"))
    # the initial log standard deviation of the policy's Gaussian (SB3's log_std_init); None: the default,
    # vitreo.train.sb3.default_log_std_init (a resumed run keeps its own)
    log_std_init: float | None = option(None, "ppo/sac: initial log standard deviation of the policy's actions "
                                        "(default: ppo 0, ppo --residual -2, sac -3; --resume: the run's own)")
    # the task's fine inputs for the observation set beside the state (vitreo.policies.wrappers.FineInputsWrapper;
    # VitreoEnv.FINE_INPUTS / SENSOR_FINE_INPUTS): none, or task; None: none (a resumed run keeps its own)
    fine_inputs: str | None = option(None, "ppo/sac: fine inputs beside the state, none or task (the task's table "
                                     "for the observation set, log-compressed: goal - tip at 0.02 mm on the "
                                     "sensors set of the iORBIS and TUM reach; default none; --resume: the run's "
                                     "own)", choices=FINE_INPUT_CHOICES)
    # the iORBIS with assembly errors drawn anew every episode (RetinalReachIORBISEnv's assembly_error_range),
    # "PHI_MAX_DEG,OFFSET_MAX_MM"; None: the nominal robot
    assembly_errors: str | None = option(None, "ppo/sac, iORBIS: assembly errors drawn per episode within "
                                         "PHI_MAX_DEG,OFFSET_MAX_MM (as `vitreo analyze assembly-errors` samples "
                                         "them)")
    safety_filter: bool = option(False, "project commands so the tool keeps the RCM and clears the retina")
    # the reward's price of each correction the filter makes (vitreo.policies.wrappers.SAFETY_CORRECTION_PENALTY,
    # with its reason); None: that default with --safety-filter; 0: the filter alone (runs before the option)
    safety_penalty: float | None = option(None, "ppo/sac with --safety-filter: reward penalty per step and per "
                                                "unit of the filter's correction |a - a_safe| (default 0.1; 0: none)")
    save_every: int = 10_000
    max_episode_steps: int = 400
    progress: bool = True
    # environment worker processes (issue #16): None = one per core (at most n_envs); 1 = every environment in
    # this process (SB3's DummyVecEnv); K > 1 = the n_envs environments split over K processes, the
    # training process and K - 1 workers (vitreo.train.vec_env). The trajectories, and so the learning,
    # do not depend on it.
    workers: int | None = option(None, "ppo/sac: processes stepping the environments, this one and K - 1 "
                                       "workers (default: one per core; 1: this process alone)", minimum=1)
    # torch threads for the policy and its updates (chosen: 1). SB3's MLPs are small, and on a CPU a second
    # torch thread mostly contends with the simulation running in the same process: measured here, SB3 PPO
    # on gymnasium's Reacher-v5 ran at 3,466 steps/s with 1 thread and 1,878 with 2 on a 2-core machine.
    torch_threads: int = 1


# The DAgger options a task may set its own default of (DAggerConfig's fields left at None take the task's
# value here, else the general one), recorded resolved in config.json.
DAGGER_GENERAL_DEFAULTS = {"rounds": 8, "beta": 0.0, "beta_decay": 0.5, "bc_steps": 6000, "safety_filter": False,
                            "action_std_floor": 1e-3, "fine_inputs": "none", "fine_outputs": 0.0,
                            "final_loss": "huber"}
# The tool change (chosen; README issue #14, the tool-change row, where each is measured): its learner must stop
# within fractions of a millimetre of fixed points of a 100 mm stage travel, so it gets the task's fine inputs;
# its stage axes Z and theta4 hardly move in the oracle's changes, so the action-std floor is 0.05 (see
# DAggerConfig.action_std_floor); its rollouts run behind the stage interlock; and a learner that stalls in
# one phase of the eleven would show the later ones to no round, so the expert takes half the steps of round 1
# (beta 0.5, decaying by 0.8 a round) and there are 20 rounds of 8000 BC steps (`vitreo eval` over 200 episodes,
# training seeds 0 and 1: 0.710 and 0.770 after round 12, 0.820 and 0.795 after round 20; seed 2 0.670; the
# log's 10 fixed seeds are too few to rank the rounds: README). Its last round is fitted on the
# mean square like the others: the clamp's +1 / -1 labels are 471 of the 115,090 frames of a 12-round aggregate,
# 16 standard deviations out, which the Huber loss's linear tail discounts as outliers (measured: that fit's
# policy 0/200, every change stalled at the first holder with its clamp command near 0; the same aggregate
# fitted on the mean square 30/40).
# Its actions are fitted log-compressed (BCConfig.fine_outputs) with the scale TC_FINE_OUTPUT_SCALE (chosen):
# 0.002 of full scale is the stage's label 0.02 mm from home (0.02 mm / APPROACH_TIME_S = 0.2 mm/s of Table 4's
# 84 mm/s), a tenth of the 0.15 mm within which the oracle enters the incision; the network's error is then a
# fraction of the label down to there. Measured (README, issue #14 tool change point 8; 200 episodes each):
# training seeds 0-2 1.000 / 0.990 / 1.000 with it, 0.820 / 0.795 / 0.670 without (the learners stalled with
# every command at zero 0.04-0.27 mm from the entry pose, where the stage's label is 0.005-0.03).
TC_FINE_OUTPUT_SCALE = 0.002
# The TUM reach (chosen; README, the TUM joint-mode DAgger row, where it is measured): the task's fine inputs
# (goal - tip and the RCM error vector, vitreo.envs.retinal_reach.TUM_FINE_INPUTS), with which training seeds
# 0-2 covered 322 / 318 / 322 of the 338 grid targets on the development machine against 296 / 322 / 322
# without (the learner that stalled 0.1-0.3 mm short of 26 targets reached them).
DAGGER_TASK_DEFAULTS = {
    "vitreo/RetinalReach-TUM-v0": {"fine_inputs": "task"},
    "vitreo/ToolChange-iORBIS-v0": {"rounds": 20, "beta": 0.5, "beta_decay": 0.8, "bc_steps": 8000,
                                    "safety_filter": True, "action_std_floor": 0.05, "fine_inputs": "task",
                                    "fine_outputs": TC_FINE_OUTPUT_SCALE, "final_loss": "mse"},
}


@dataclass
class DAggerConfig:
    """``vitreo train dagger`` (Ross, Gordon & Bagnell 2011, "A reduction of imitation learning and structured
    prediction to no-regret online learning"): BC on expert data (round 0), then ``rounds`` rounds of rolling
    the current policy out, relabelling every visited state with the analytic expert and retraining on the
    aggregate."""

    env_id: str = option(DEFAULT_ENV_ID, "environment id (see `vitreo envs`)", flag="env")
    out: str = option("runs/dagger", _OUT)
    obs_set: str = option("privileged", _OBS_SET_HELP, choices=_OBS_SETS)
    action_mode: str | None = None  # the environment's action mode (None: its default)
    dataset: str = option("", "LeRobotDataset of demonstrations for round 0 (default: expert rollouts)")
    # rounds and BC steps per round (chosen: 8 and 6000, the defaults that meet issue #14's TUM joint-mode row;
    # measured there, 2000 steps per round left the policy at 0.6-0.9 success on 10 seeds after 7 rounds, and
    # retraining round 6's aggregate for 6000 steps instead lifted it from 15/20 to 19/20: the final approach,
    # 0.05 mm, needs the lower loss)
    # None here and in the fields below: the task's default (vitreo.train.dagger.TASK_DEFAULTS: the tool change
    # has its own), else the general one (vitreo.train.dagger.GENERAL_DEFAULTS: the values in these comments)
    rounds: int | None = option(None, "DAgger rounds after the initial BC (default 8; the tool change 20)",
                                minimum=0)
    episodes_per_round: int = option(20, "learner rollouts relabelled per round", minimum=1)
    initial_episodes: int = option(20, "expert episodes of round 0 when no --dataset is given", minimum=1)
    # beta_i = beta * beta_decay^(i-1) in round i >= 1: the probability that a step executes the expert's
    # action. 0 (chosen default) is the schedule Ross et al. 2011 found to work best in practice, beta_i =
    # I(i = 1): round 0's policy is trained on the expert's own rollouts, later rounds roll the learner alone.
    beta: float | None = option(None, "round 1's probability of executing the expert's action (decays per "
                                "round; default 0; the tool change 0.5)", minimum=0.0)
    beta_decay: float | None = None  # 0.5; the tool change 0.8
    # the reach tasks' target region of every rollout (None: the env's EXPERT_TARGET_REGION, where its analytic
    # expert reaches (nearly) every target: "visible", the region of the evaluation grid, on the iORBIS (338 of
    # its 338 points) and TUM (322: 16 lie past its actuators' travel) robots, "patch" on the two-arm robot;
    # the other tasks have none)
    target_region: str | None = option(None, "reach tasks: where rollouts draw their targets (default: where "
                                       "the expert reaches (nearly) all: visible; the two-arm robot's patch)",
                                       choices=("patch", "visible"))
    bc_steps: int | None = option(None, "BC gradient steps per round (from scratch on the aggregate; default "
                                  "6000; the tool change 8000)", minimum=1)
    eval_episodes: int = option(10, "episodes of each round's policy on fixed seeds, for log.csv", minimum=0)
    # the coarse grid of log.csv's eval_coverage (reach tasks; 0: not measured). Chosen: 9 degrees, a few
    # dozen targets on the default eye and a few seconds per round, where `vitreo eval --targets grid` uses
    # the 3-degree grid of 338
    coverage_spacing_deg: float = option(9.0, "reach tasks: spacing (deg) of the target grid of log.csv's "
                                         "eval_coverage (0: not measured)", minimum=0.0)
    seed: int = option(0, _SEED, minimum=0)
    batch_size: int = 256
    lr: float = 1e-3
    # Actions predicted per state (chosen: 1, where BC's default is 8). A relabelled frame's label is the
    # expert's action at that state, but the frames after it are states the *learner* chose, so a chunk of
    # the following labels is not the expert's own future. Measured here (10 expert episodes + 2 rounds of
    # 5, 1500 steps per round, 30 evaluation seeds): chunk 8 -> success 0.37, chunk 1 -> 0.80.
    chunk: int = 1
    # leave the velocities out of the policy's input (see BCConfig.drop_velocities; chosen: on; config.json
    # records off for a state without velocity entries)
    drop_velocities: bool = True
    # BCConfig.action_std_floor of every round's BC. Measured on the tool change, whose stage Z and theta4
    # axes hardly move in the expert's changes (standard deviations 0.0008 and 0 of full scale): on round 2's
    # aggregate, with the floor at 1e-3 the loss stood at 0.43 (the learner's small Z / theta4 corrections,
    # divided by 1e-3, outweigh every other axis); at 0.05, 0.02-0.03
    action_std_floor: float | None = option(None, "bc, dagger: the smallest action standard deviation the loss "
                                            "normalizes by (full-scale units; default 1e-3; the tool change 0.05)",
                                            minimum=1e-6)
    # Every round's BCConfig.fine_inputs ("none"; the tool change "task": its holders' and home offsets; the TUM
    # reach "task": goal - tip and the RCM error, with the privileged state)
    fine_inputs: str | None = option(None, "bc, dagger: fine inputs beside the state: none, or task (the task's "
                                     "FINE_INPUTS; dagger's default: task on the tool change and the TUM reach "
                                     "(privileged state), else none)",
                                     choices=FINE_INPUT_CHOICES)
    # Every round's BCConfig.fine_outputs (0: the actions themselves; the tool change TC_FINE_OUTPUT_SCALE)
    fine_outputs: float | None = option(None, "bc, dagger: fit log-compressed actions with this scale (full-scale "
                                        "units; 0: the actions themselves; dagger's default: "
                                        "0.002 on the tool change, else 0)", minimum=0.0)
    # Every round's BCConfig.loss (default "mse", the behaviour before the option, with which every DAgger row of
    # the README was measured). "huber" on the TUM reach in joint mode (README, issue #14's rows): BC retrained
    # with it on the final aggregates of the "mse" runs of seeds 0 and 1 reached 104 / 104 of the 104 grid
    # targets within 4 mm of the unreachable band that the analytic expert reaches ("mse": 102 / 97); whole
    # DAgger runs with it, seeds 0-2: 321, 319 and 310 of the grid's 338 ("mse": 320, 315, 322), no better.
    loss: str = option("mse", LOSS_HELP, choices=LOSSES)
    # The loss of the last round's BC only, the run's policy (the rounds before it, whose policies collect the
    # rollouts, train with `loss`). Chosen: "huber". Measured here on the TUM reach in joint mode, the final
    # aggregates of DAgger runs with seeds 0-3 (the mean square in every round) refitted with it: 322, 322,
    # 322 and 319 of the grid's 338 (0.951 on the mean; the analytic reaches 322), against 320, 315, 322 and
    # 314 with the mean square (0.940); with "huber" in every round too, 321, 319 and 310 (seeds 0-2): the
    # mean square's learners, which stall next to the unreachable band, collect the labels there that the
    # robust fit then uses (README, issue #14's rows).
    # (None: the task's default, vitreo.train.config.DAGGER_TASK_DEFAULTS: "huber", on the tool change "mse")
    final_loss: str | None = option(None, "dagger: the loss of the last round's BC, the run's policy (default huber, "
                                    "the tool change mse; the rounds before it: --loss)", choices=LOSSES)
    # the safety filter around every rollout, the log's evaluation and `vitreo eval` of the run
    # (vitreo.policies.wrappers.SafetyFilterWrapper; on the tool change, the stage interlock). None: off, on the
    # tool change on (the stage interlock, as the iORBIS locks its stage during surgery: Chen et al. 2021,
    # section 3.3)
    safety_filter: bool | None = None
    hidden: int = 256
    layers: int = 3
    max_episode_steps: int | None = None  # None: the task's own
    progress: bool = True
    # torch threads for BC training and the rollouts' inference (chosen: 1). Measured here on the 2-core
    # machine under other load: a BC step (batch 256, 3 x 256 MLP) took 3.9 ms with 1 thread and 246 ms with 2.
    torch_threads: int = 1
