"""`mocapkit d4rl collect|generate|import|eval` (Minari datasets, offline; rollouts of trained
policies) and `mocapkit train bc` (registered on the `train` sub-app in `cli/app.py`)."""

from __future__ import annotations

from pathlib import Path

import typer

from mocapkit.cli import train as train_cli
from mocapkit.cli.common import command, console, parse_stages, progress_bar
from mocapkit.errors import UsageError

app = typer.Typer(
    help=("Offline RL (Minari D4RL AntMaze / Kitchen): collect and import data (no network), "
          "evaluate trained policies in the real environments.\n\n"
          "Example: mocapkit d4rl import D4RL/antmaze/medium-diverse-v1 --out data/antmaze"),
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)


DATASET_ID = typer.Option(..., "--dataset-id", help="Minari id to create, namespace/name-vN, "
                          "under $MINARI_DATASETS_PATH.")


@app.command("collect")
@command(writes=True)
def collect(
    env_id: str = typer.Argument(..., help="AntMaze_* (e.g. AntMaze_Medium_Diverse_GR-v4) or "
                                           "FrankaKitchen-v1."),
    episodes: int = typer.Option(..., "--episodes", min=1, help="Episodes to record."),
    max_steps: int = typer.Option(..., "--max-steps", "-T", min=1, help="Steps per episode at "
                                  "most (the env's time limit or termination may end it first)."),
    dataset_id: str = DATASET_ID,
    policy: str = typer.Option(None, "--policy", help="Action source: random (uniform "
                               "over the action space; the default) or a `train bc` RUN (a "
                               "random latent per episode, or latents from --prior)."),
    prior: Path = typer.Option(None, "--prior", help="A `train prior` run on the policy's "
                               "latents: sample the latents from it."),
    temperature: float = typer.Option(1.0, "--temperature", help="Prior sampling temperature."),
    seed: int = typer.Option(None, "--seed", help="Episode i resets with seed + i (default "
                             "0); the policy's sampler is seeded with it."),
) -> None:
    """Record environment episodes into a local Minari dataset (for tests and your own data).

    AntMaze v4 runs with D4RL's continuing_task=True, reset_target=False; FrankaKitchen-v1 with
    the mixed tasks (microwave, kettle, bottom burner, light switch).

    Example: mocapkit d4rl collect FrankaKitchen-v1 --episodes 10 -T 280 --dataset-id
    local/kitchen-v0
    """
    from mocapkit.pipelines.offline import collect_episodes

    with progress_bar("collecting", "episodes") as progress:
        folder = collect_episodes(env_id, episodes, max_steps, dataset_id,
                                  policy=policy or "random",
                                  prior=str(prior) if prior else None, seed=seed or 0,
                                  progress=progress, temperature=temperature)
    console.print(f"collected {episodes} episodes of {env_id} -> Minari dataset {dataset_id} "
                  f"({folder})", highlight=False)


@app.command("generate")
@command(writes=True)
def generate(
    family: str = typer.Argument(..., help="antmaze (Kitchen's D4RL data was human "
                                           "teleoperation: it cannot be regenerated)."),
    maze: str = typer.Option(..., "--maze", help="umaze | medium | large | FILE: a text maze "
                             "(# wall, . free, r start, g goal, c both; one R and one G: the "
                             "evaluation start and goal)."),
    mode: str = typer.Option("diverse", "--mode", help="diverse: starts and goals from the "
                             "Diverse_GR map's cells (a file's r/c and g/c cells); play: the "
                             "AntMaze_Medium-v4 / _Large-v4 maps (a file's g cells as goals)."),
    samples: int = typer.Option(..., "--samples", min=1, help="Environment steps in all (D4RL: "
                                "1,000,000 = 1,000 episodes of 1,000 steps)."),
    dataset_id: str = DATASET_ID,
    policy: str = typer.Option(None, "--policy", help="shipped (the goal-reaching ant "
                               "mocapkit ships, mocapkit/assets/antgoal; the default), random "
                               "(uniform actions), or a `train antgoal` RUN or policy "
                               "directory."),
    seed: int = typer.Option(None, "--seed", min=0, help="Episode i resets with seed + i "
                             "(default 0) and draws its noise from its own generator."),
    envs: int = typer.Option(None, "--envs", min=1, help="Environments stepped in parallel "
                             "processes (default 1; up to the number of cores); the same seed "
                             "and --envs give identical arrays."),
    action_noise: float = typer.Option(0.2, "--action-noise", min=0.0, help="Std of the "
                                       "Gaussian noise added to every action before clipping "
                                       "to [-1, 1]."),
    split_on_success: bool = typer.Option(False, "--split-on-success", help="The older, "
                                          "pre-v1 procedure: a new goal and a new episode at "
                                          "each success, a reset after 500 steps without one."),
) -> None:
    """Generate a D4RL-style AntMaze dataset locally, as Minari's AntMaze v1 data was made.

    AntMaze v4 (continuing task, fixed goal, 1000-step episodes, each with a new start and
    goal), a breadth-first waypoint planner on the maze grid, the policy on the observation
    and the vector to the next waypoint, N(0, 0.2^2) action noise, the infos goal, success,
    qpos and qvel, and an eval_env_spec with one fixed start R and goal G. Writes a local
    Minari dataset that `mocapkit d4rl import` reads; an interrupted run leaves nothing
    behind.

    Example: mocapkit d4rl generate antmaze --maze medium --mode diverse --samples 1000000
    --dataset-id local/antmaze-medium-diverse-v1 --envs 2
    """
    from mocapkit.offline.generate import SHIPPED_POLICY, GenerateConfig
    from mocapkit.offline.generate import generate as run_generate
    from mocapkit.progress import Progress

    if family != "antmaze":
        extra = (" (Kitchen's D4RL data was human teleoperation and cannot be regenerated)"
                 if family == "kitchen" else "")
        raise UsageError(f"d4rl generate makes antmaze datasets, not {family!r}{extra}")
    config = GenerateConfig(maze=maze, dataset_id=dataset_id, samples=samples, mode=mode,
                            policy=policy or SHIPPED_POLICY, seed=seed or 0, envs=envs or 1,
                            action_noise=action_noise,
                            split_on_success=split_on_success)
    bar = Progress("generating", samples, unit="samples")
    try:
        result = run_generate(config, progress=lambda done, total, successes: bar.update(
            done, total, **{"episodes at the goal": successes}))
    finally:
        bar.close()
    console.print(f"generated {result.episodes} episodes, {result.samples:,} steps "
                  f"({result.samples_per_s:,.0f} samples/s), {result.successful_episodes} "
                  f"reached their goal -> Minari dataset {dataset_id} ({result.folder}); "
                  f"import it with: mocapkit d4rl import {dataset_id} --out DIR",
                  highlight=False)


@app.command("import")
@command(writes=True)
def import_(
    source: str = typer.Argument(..., help="Minari dataset id under $MINARI_DATASETS_PATH "
                                           "(default ~/.minari/datasets), e.g. "
                                           "D4RL/kitchen/mixed-v2, or a dataset folder."),
    out: Path = typer.Option(..., "--out", "-o", help="New output dataset directory."),
    shard_mb: float = typer.Option(256.0, "--shard-mb", help="Shard size target in MB "
                                   "(episodes are never split)."),
) -> None:
    """Import a local Minari dataset as an `offline` mocapkit dataset (never downloads).

    One clip per episode: observations by field, actions, rewards, terminations, truncations
    and numeric infos, with Minari's dtypes; a manifest with statistics and the source's
    content hash. A missing dataset names the folder to copy it into.

    Example: mocapkit d4rl import D4RL/antmaze/medium-diverse-v1 --out data/antmaze
    """
    from mocapkit.offline.minari_io import import_minari

    with progress_bar("importing", "episodes") as progress:
        manifest = import_minari(source, out, shard_bytes=int(shard_mb * 1e6), progress=progress)
    console.print(f"imported {manifest.config['minari_dataset_id']}: {len(manifest.clips)} "
                  f"episodes, {manifest.total_frames:,} steps -> {out}", highlight=False)


@command(writes=True, reads=True)
def train_bc(
    data: Path = typer.Option(None, "--data", "-d", help="Offline dataset (from `mocapkit d4rl "
                              "import`)."),
    env: str = typer.Option(None, "--env", help="antmaze | kitchen: the paper's settings for "
                            "the environment (default: the one the dataset was recorded in)."),
    out: Path = train_cli.OUT, resume: Path = train_cli.RESUME, steps: int = train_cli.STEPS,
    batch_size: int = typer.Option(None, "--batch-size", min=1, help="Steps per batch and "
                                   "process (paper: 256)."),
    lr: float = train_cli.LR, seed: int = train_cli.SEED, device: str = train_cli.DEVICE,
    val_clips: str = typer.Option(None, "--val-clips", help="Validation steps: comma-separated "
                                  "EPISODE or EPISODE:START-END (e.g. episode_3,episode_7:0-100);"
                                  " default a deterministic 10 % (whole episodes when there are "
                                  ">= 10, else each episode's last 10 %)."),
    checkpoint_every: int = train_cli.CHECKPOINT_EVERY, eval_every: int = train_cli.EVAL_EVERY,
    log_every: int = train_cli.LOG_EVERY, workers: int = train_cli.WORKERS,
    keep_checkpoints: int = train_cli.KEEP_CHECKPOINTS, threads: int = train_cli.THREADS,
) -> None:
    """Train the encoder (next 5 observations -> latent) and the latent-conditioned BC policy
    jointly on an offline dataset (paper App. C.6: 0.2M steps, batch 256, Adam 3e-4, KL 1e-3;
    AntMaze 8-d latents, Kitchen 10-d with 4 stacked observations).

    metrics.json gets val_action_error (mean ||pi(s, z) - a|| on the validation steps, z the
    encoder's mean) and val_action_error_zero (predicting zeros), and the same on the training
    steps.

    Example: mocapkit train bc --data data/antmaze --env antmaze --out runs/antmaze-bc
    """
    from mocapkit.offline.models import BCTrainConfig, bc_config
    from mocapkit.offline.training import dataset_env_family, open_offline
    from mocapkit.train.config import replace_config
    from mocapkit.train.run_dir import RunDir

    run, resumed = train_cli.resolve_run(out, resume)
    if resumed:
        base = RunDir(run).read_config(BCTrainConfig)
        if env is not None and env != base.env:
            raise UsageError(f"--env {env}: {run} is a {base.env} run")
    elif data is None:
        raise UsageError("--data is required (or --resume RUN to continue a run)")
    else:
        env = env or dataset_env_family(open_offline(data))
        if env is None:
            raise UsageError(f"--data {data}: the environment is unknown; pass --env antmaze "
                             "or kitchen")
        base = bc_config(env)
    config = replace_config(base, steps=steps, batch_size=batch_size, lr=lr, seed=seed,
                            device=device, val_clips=val_clips, checkpoint_every=checkpoint_every,
                            eval_every=eval_every, log_every=log_every, num_workers=workers,
                            keep_checkpoints=keep_checkpoints, threads=threads)
    from mocapkit.pipelines.offline import train_bc_stage

    train_cli.run_trainer(lambda ctx: train_bc_stage(config, data, run, resume=resumed, ctx=ctx),
                          run, config.device)


@app.command("eval")
@command(writes=True, reads=True)
def eval_(
    policy: str = typer.Option(..., "--policy", help="A train bc RUN."),
    prior: Path = typer.Option(None, "--prior", help="train prior run on this policy's "
                               "latents: adds prior-sampled latents as a source."),
    episodes: int = typer.Option(10, "--episodes", min=1, help="Episodes per latent "
                                 "source."),
    seed: int = typer.Option(None, "--seed", help="Episode i resets with seed + i (default 0; "
                             "the same episodes for every source); the prior's sampling is "
                             "seeded too."),
    data: Path = typer.Option(None, "--data", "-d", help="Offline dataset whose episodes are "
                              "re-enacted (default: the one the policy was trained on)."),
    max_steps: int = typer.Option(None, "--max-steps", "-T", min=1, help="Steps per episode "
                                  "at most (default: the environment's time limit)."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0, help="Prior sampling "
                                      "temperature (0: most likely component's mean)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                               "cuda for the networks."),
) -> None:
    """Roll a trained policy out in the real environment: latents re-enacted from dataset
    episodes (the encoder on their futures) and, with --prior, sampled from the prior.

    Prints a table and writes RUN/eval.json: success_rate (AntMaze), completed_subtasks_mean
    (Kitchen), return_mean and episodes per latent source.

    Example: mocapkit d4rl eval --policy runs/antmaze-bc --prior runs/antmaze-prior --episodes 20
    """
    from rich.table import Table

    from mocapkit.offline.evaluate import EVAL_NAME
    from mocapkit.pipelines.offline import evaluate_policy
    from mocapkit.train.distributed import resolve_device

    report = evaluate_policy(policy, prior, episodes=episodes, seed=seed or 0, data=data,
                             max_steps=max_steps, temperature=temperature,
                             device=str(resolve_device(device)),
                             progress=lambda name: console.print(
                                 f"rolling out: {name} latents", highlight=False))
    table = Table(title=f"{report['env_id']}: {episodes} episodes per latent source")
    for column in ("latents", "success rate", "completed subtasks", "return", "steps"):
        table.add_column(column, justify="left" if column == "latents" else "right")
    for name, result in report["sources"].items():
        steps = [record["steps"] for record in result["per_episode"]]
        table.add_row(name, _maybe(result.get("success_rate"), "{:.0%}"),
                      _maybe(result.get("completed_subtasks_mean"), "{:.2f}"),
                      f"{result['return_mean']:.2f}", f"{sum(steps) / len(steps):.0f}")
    console.print(table)
    console.print(f"-> {Path(policy) / EVAL_NAME}", highlight=False)


def _maybe(value: float | None, fmt: str) -> str:
    return "-" if value is None else fmt.format(value)


def _run_offline(env: str, source: str, out: Path, stages: str | None, **settings) -> None:
    from mocapkit.pipelines import offline

    force = settings.pop("force")
    seeds = settings.pop("seeds")
    integrations = settings.pop("integrations")
    if seeds is not None:
        try:
            settings["seeds"] = tuple(int(seed) for seed in seeds.split(","))
        except ValueError:
            raise UsageError(f"--seeds {seeds}: give integers separated by commas") from None
    if integrations is not None:
        settings["integrations"] = tuple(name.strip() for name in integrations.split(","))
        unknown = sorted(set(settings["integrations"]) - set(offline.INTEGRATION_ORDER))
        if unknown:
            raise UsageError(f"--integrations: unknown {', '.join(unknown)} (choose from "
                             f"{', '.join(offline.INTEGRATION_ORDER)})")
    config = offline.OfflinePipelineConfig(
        env, source, str(out), **{name: value for name, value in settings.items()
                                  if value is not None})
    outcomes = offline.run(config, parse_stages(stages),
                           log=lambda line: console.print(line, highlight=False, markup=False),
                           force=force)
    ran = [o.name for o in outcomes if o.status == "ran"]
    console.print(f"{env} pipeline in {out}: ran {', '.join(ran) or 'nothing'}; "
                  f"{sum(o.status == 'skipped' for o in outcomes)} up to date", highlight=False)
    if any(o.name == "train_highlevel" and o.status != "not selected" for o in outcomes):
        console.print(f"-> {out / offline.COMPARE_PNG}", highlight=False)


_SOURCE = typer.Argument(..., help="Minari dataset id under $MINARI_DATASETS_PATH or a "
                       "dataset folder.")
_OUT = typer.Option(..., "--out", "-o", help="Pipeline directory (created; re-runs continue it).")
_STAGES = typer.Option(None, "--stages", help="Comma-separated subset of import, train_bc, "
                       "encode, train_prior, train_highlevel (default: the first four; "
                       "train_highlevel is opt-in).")
_BC_STEPS = typer.Option(None, "--bc-steps", min=1, help="BC training steps (default 200,000).")
_PRIOR_STEPS = typer.Option(None, "--prior-steps", min=1, help="Prior training steps (default "
                            "1,000,000).")
_BATCH = typer.Option(None, "--bc-batch-size", min=1, help="BC batch (default 256).")
_SEED = typer.Option(None, "--seed", help="Seed of both trainers (default 0).")
_DEVICE = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                       "cuda.")
_HL_SAMPLES = typer.Option(None, "--highlevel-samples", min=1, help="train_highlevel: "
                           "environment samples per run (default 100,000).")
_SEEDS = typer.Option(None, "--seeds", help="train_highlevel: seeds, comma-separated (default "
                      "0); one run per integration and seed.")
_HL_PRESET = typer.Option(None, "--highlevel-preset", help="train_highlevel: offline | "
                          "transfer | cpu (the default; `train highlevel --help`).")
_INTEGRATIONS = typer.Option(None, "--integrations", help="train_highlevel: comma-separated "
                             "subset of none, explore, regularize, options (default: all).")
_HL_EVAL_EVERY = typer.Option(None, "--highlevel-eval-every", min=1, help="train_highlevel: "
                              "samples between evaluations (default: a tenth of the samples).")
_HL_EVAL_EPISODES = typer.Option(None, "--highlevel-eval-episodes", min=1, help="train_"
                                 "highlevel: episodes per evaluation (default 50).")
_FORCE = typer.Option(False, "--force", help="When a finished stage's settings or inputs "
                      "changed and later stages' outputs exist, move the old outputs aside "
                      "(NAME.replaced-N) and re-run; without it the run stops.")
_HL_WORKERS = typer.Option(None, "--highlevel-workers", min=1, help="train_highlevel: runs "
                           "trained at once, a process each (default 1; give each its own "
                           "core: runs use 1 thread).")


def _offline_run_command(env: str, doc: str):
    """The `run antmaze` / `run kitchen` command: the same flags and stages, one family each."""

    def run_family(source: str = _SOURCE, out: Path = _OUT, stages: str = _STAGES,
                   bc_steps: int = _BC_STEPS, prior_steps: int = _PRIOR_STEPS,
                   bc_batch_size: int = _BATCH, seed: int = _SEED, device: str = _DEVICE,
                   highlevel_samples: int = _HL_SAMPLES, seeds: str = _SEEDS,
                   highlevel_preset: str = _HL_PRESET, integrations: str = _INTEGRATIONS,
                   highlevel_eval_every: int = _HL_EVAL_EVERY,
                   highlevel_eval_episodes: int = _HL_EVAL_EPISODES,
                   highlevel_workers: int = _HL_WORKERS, force: bool = _FORCE) -> None:
        _run_offline(env, source, out, stages, bc_steps=bc_steps, prior_steps=prior_steps,
                     bc_batch_size=bc_batch_size, seed=seed, device=device,
                     highlevel_samples=highlevel_samples, seeds=seeds,
                     highlevel_preset=highlevel_preset, integrations=integrations,
                     highlevel_eval_every=highlevel_eval_every,
                     highlevel_eval_episodes=highlevel_eval_episodes,
                     highlevel_workers=highlevel_workers, force=force)

    run_family.__name__ = run_family.__qualname__ = f"run_{env}"
    run_family.__doc__ = doc
    return command(writes=True, reads=True)(run_family)


_RERUN = """
    A re-run skips every finished stage whose inputs are unchanged; a killed training stage
    continues from its latest checkpoint. Outputs: OUT/data, OUT/bc, OUT/latents, OUT/prior,
    OUT/highlevel/INTEGRATION-seedK, OUT/compare.png.
"""
_ANTMAZE = """AntMaze: import -> train bc (8-d latents) -> encode -> train prior, resumably;
    then, opted into with --stages, train_highlevel: one high-level SAC run per prior
    integration and seed and OUT/compare.png of them (the paper's Fig. 8 at the chosen scale).
""" + _RERUN + """
    Example: mocapkit run antmaze mocapkit/antmaze-medium-diverse-v1 --out runs/antmaze
    --stages import,train_bc,encode,train_prior,train_highlevel --seeds 0,1 --highlevel-workers 2
    """
_KITCHEN = """Kitchen: import -> train bc (10-d latents, 4 stacked observations) -> encode ->
    train prior, resumably; train_highlevel (opt-in with --stages) as in `run antmaze`.
""" + _RERUN + """
    Example: mocapkit run kitchen D4RL/kitchen/mixed-v2 --out runs/kitchen
    """
run_antmaze = _offline_run_command("antmaze", _ANTMAZE)
run_kitchen = _offline_run_command("kitchen", _KITCHEN)
