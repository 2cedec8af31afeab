"""`mocapkit run humanoid` and `mocapkit quickstart` (the humanoid pipeline on bundled data)."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import typer
from rich.table import Table

from mocapkit.cli.common import command, console, parse_stages
from mocapkit.errors import UsageError
from mocapkit.fileio import is_occupied

QUICKSTART_STAGES = ("convert", "train_vae", "encode", "train_prior", "sample")


def _log(line: str) -> None:
    console.print(line, style="bold cyan", highlight=False, markup=False)


@command(writes=True, reads=True)
def run_humanoid(
    sources: list[Path] = typer.Argument(..., help="Motion files or folders (AMC, AMASS .npz, "
                                         "dm_control .h5, or a converted dataset's h5)."),
    out: Path = typer.Option(..., "--out", "-o", help="Pipeline directory (created, or "
                             "continued when it exists)."),
    stages: str = typer.Option(None, "--stages", help="Comma-separated subset of convert, "
                               "train_vae, encode, train_prior, sample, train_lowlevel "
                               "(default: all)."),
    subset: str = typer.Option(None, "--subset", help="convert --subset (e.g. "
                               "cmu_locomotion_small)."),
    vae_steps: int = typer.Option(None, "--vae-steps", min=1, help="VAE steps (default 100k)."),
    prior_steps: int = typer.Option(None, "--prior-steps", min=1, help="Prior steps (default "
                                    "1M)."),
    lowlevel_steps: int = typer.Option(None, "--lowlevel-steps", min=1,
                                       help="V-MPO updates (default 2M)."),
    val_clips: str = typer.Option(None, "--val-clips", help="Validation clips / frame ranges "
                                  "for the VAE and the prior (ID or ID:START-END, comma-sep)."),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Conversion processes."),
    seed: int = typer.Option(None, "--seed", help="Seed of every stage (default 0)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                               "cuda."),
    force: bool = typer.Option(False, "--force", help="When a finished stage's settings or "
                               "inputs changed and later stages' outputs exist, move the old "
                               "outputs aside (NAME.replaced-N) and re-run; without it the run "
                               "stops."),
) -> None:
    """The humanoid pipeline: convert -> train vae -> encode -> train prior -> sample ->
    train lowlevel, resumably (finished stages with unchanged inputs are skipped; a killed
    training stage continues from its checkpoint). Trainers use the paper's settings unless
    overridden.

    Example: mocapkit run humanoid ~/data/cmu --subset cmu_locomotion_small --out runs/h
    """
    from mocapkit.pipelines import humanoid

    overrides = {"val_clips": val_clips} if val_clips else {}
    config = humanoid.HumanoidConfig(
        sources=[str(s) for s in sources], out=str(out), subset=subset, workers=workers,
        seed=seed or 0, device=device,
        vae={**overrides, **({"steps": vae_steps} if vae_steps else {})},
        prior={**overrides, **({"steps": prior_steps} if prior_steps else {})},
        lowlevel={"steps": lowlevel_steps} if lowlevel_steps else {})
    outcomes = humanoid.run(config, parse_stages(stages), log=_log, force=force)
    print_outputs(out, outcomes)


@command(writes=True, reads=True)
def quickstart(
    out: Path = typer.Option(..., "--out", "-o", help="Output directory (created)."),
    lowlevel: bool = typer.Option(False, "--with-lowlevel/--without-lowlevel", help="Also train "
                                  "a tiny V-MPO low-level policy (a few more minutes)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or "
                               "cuda."),
) -> None:
    """The whole pipeline on the bundled 10 s CMU clip (subject 01, trial 01) in a few CPU
    minutes: convert -> train vae -> encode -> train prior -> sample, with small step counts.
    Then prints the `inspect` view of the converted data and where every output went.
    Re-running continues in OUT.

    Example: mocapkit quickstart --out runs/quickstart
    """
    from mocapkit.outputs import output_lock

    with output_lock(out):
        _quickstart(out, lowlevel, device)


def _quickstart(out: Path, lowlevel: bool, device: str) -> None:
    from mocapkit.pipelines import humanoid
    from mocapkit.sources.cmu import bundled_clip

    source = out / "source"
    if is_occupied(out) and not (out / "pipeline.json").exists():
        raise UsageError(f"--out {out} exists and is not a quickstart directory")
    source.mkdir(parents=True, exist_ok=True)
    amc, asf = bundled_clip()
    for packed, name in ((amc, "01_01.amc"), (asf, "01.asf")):
        target = source / name
        if not target.exists():
            target.write_bytes(gzip.decompress(packed.read_bytes()))
    shutil.copyfile(amc.parent / "ATTRIBUTION.md", source / "ATTRIBUTION.md")
    preset = dict(humanoid.QUICKSTART)
    config = humanoid.HumanoidConfig(sources=[str(source)], out=str(out), device=device,
                                     **preset)
    stages = list(QUICKSTART_STAGES) + (["train_lowlevel"] if lowlevel else [])
    outcomes = humanoid.run(config, stages, log=_log)
    _print_dataset(out / "data")
    print_outputs(out, outcomes)
    _show_shipped_controller(out)
    print_next_steps(out)


def _show_shipped_controller(out: Path) -> None:
    """The shipped controller tracking the bundled DeepMimic walk in physics (OUT/walk, the
    converted clip, and OUT/shipped-report, `lowlevel-report shipped`); one line when no
    controller ships."""
    from mocapkit.pipelines.convert import ConvertConfig, run_convert
    from mocapkit.pipelines.lowlevel import report_lowlevel
    from mocapkit.runs import SHIPPED, shipped_root
    from mocapkit.sources.deepmimic import bundled_clip as bundled_walk

    if not (shipped_root() / "lowlevel" / "config.json").is_file():
        console.print("shipped controller: none ships yet (docs/lowlevel.md); `mocapkit "
                      "lowlevel-report RUN` shows a run of your own in physics", highlight=False)
        return
    walk, report = out / "walk", out / "shipped-report"
    if not (walk / "manifest.json").is_file():
        run_convert(ConvertConfig(sources=[str(bundled_walk())], out=str(walk)))
    if not (report / "report.json").is_file():
        report_lowlevel(SHIPPED, walk, report, episodes=1)
    figures = json.loads((report / "report.json").read_text())["per_clip"]
    for clip, clip_figures in figures.items():
        console.print(f"shipped controller on {clip}: {clip_figures['seconds_to_termination']:.1f}"
                      f" s before the first fall, reward/step "
                      f"{clip_figures['reward_per_step']:.3f}, MPJPE "
                      f"{clip_figures['mpjpe_cm']:.1f} cm; filmstrip {report / 'tracking.png'}",
                      highlight=False)


def _print_dataset(data: Path) -> None:
    """The `inspect` view of the converted data (the quickstart's inspect step)."""
    from mocapkit.cli.datasets import inspect

    console.print(f"[bold]inspect {data}[/]")
    inspect(data, as_json=False)


def print_outputs(out: Path, outcomes) -> None:
    """Where every output went, with the headline figures of each stage."""
    table = Table(title=f"outputs in {out}")
    table.add_column("stage")
    table.add_column("status")
    table.add_column("output", overflow="fold")
    table.add_column("figures", overflow="fold")
    for outcome in outcomes:
        if outcome.status == "not selected":
            continue
        for _, path in outcome.outputs.items():
            table.add_row(outcome.name, outcome.status, path, _figures(Path(path)))
    console.print(table)
    console.print(f"pipeline state: {out / 'pipeline.json'}; settings: {out / 'config.json'}")


def print_next_steps(out: Path) -> None:
    """The quickstart's pictures, what its numbers mean, and where to go from here."""
    pictures = [out / stage / "curves.png" for stage in ("vae", "prior", "lowlevel")]
    pictures = [p for p in pictures if p.is_file()]
    samples = sorted((out / "samples" / "figures").glob("*.png"))
    lines = ["[bold]pictures[/]"]
    lines += [f"  learning curves   {p}" for p in pictures]
    lines += [f"  samples           {p}" for p in samples]
    lines.append(f"  any clip          mocapkit plot {out / 'data'} --out clip.png")
    vae = _metrics(out / "vae")
    prior = _metrics(out / "prior")
    lines.append("[bold]what the numbers mean[/]")
    if vae:
        lines.append(
            f"  VAE: validation MPJPE {vae.get('val_mpjpe_cm', float('nan')):.1f} cm (mean "
            f"body-position error of the held-out last 2 s after encoding and decoding) after "
            f"{vae.get('steps', 0):,} steps on one 10 s clip; examples/cmu_01_01.py trains "
            "longer on a whole real clip (README: Benchmarks and examples), and "
            "examples/cmu_multiclip.py on five trials validated on an unseen one.")
    if prior:
        lines.append(
            f"  prior: validation NLL {prior.get('val_nll_per_dim', float('nan')):.2f} nats per "
            "latent dimension against "
            f"{prior.get('baseline_fitted_gaussian_nll_per_dim', float('nan')):.2f} for a "
            "Gaussian fitted to the training latents (lower is better; below it, the prior "
            "predicts the motion).")
    mcap = sorted((out / "data").glob("*.mcap"))
    lines += [
        "[bold]next steps[/]",
        f"  view the motion in Foxglove: open {mcap[0] if mcap else out / 'data'} (Foxglove app "
        "or app.foxglove.dev, Open local file), add a 3D panel and set its display frame to "
        "`world`: the topic /mocapkit/transforms (foxglove.FrameTransforms, a frame per body) "
        "places the bodies of /mocapkit/scene (foxglove.SceneUpdate); the samples are in "
        f"{out / 'samples'}; the raw frames of every array are on /mocapkit/frames.",
        "  convert your own motion capture: mocapkit convert ~/cmu/subjects/01 --out "
        "data/v2020 (CMU: the subject's .asf beside its .amc files; AMASS: .npz files or "
        "folders; see datasets.md)",
        "  train the whole pipeline on it: mocapkit run humanoid ~/cmu/subjects/01 --out "
        "runs/mine --vae-steps 20000 --prior-steps 20000 (mocapkit run humanoid --help)",
    ]
    for line in lines:
        console.print(line, highlight=False, soft_wrap=True)


def _metrics(run: Path) -> dict:
    path = run / "metrics.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _figures(path: Path) -> str:
    metrics = path / "metrics.json"
    if metrics.is_file():
        data = json.loads(metrics.read_text())
        keys = [k for k in ("train_mpjpe_cm", "val_mpjpe_cm", "val_nll_per_dim",
                            "baseline_fitted_gaussian_nll_per_dim", "eval_reward_per_step",
                            "zero_action_reward_per_step") if k in data]
        return ", ".join(f"{k} {data[k]:.3f}" for k in keys)
    manifest = path / "manifest.json"
    if manifest.is_file():
        data = json.loads(manifest.read_text())
        return f"{data['kind']}: {data['totals']['clips']} clips, {data['totals']['frames']} frames"
    return ""
