"""The `mocapkit` Typer application: every command is registered here."""

from __future__ import annotations

import sys

import typer

from mocapkit import __version__
from mocapkit.cli import (
    antgoal,
    convert,
    d4rl,
    datasets,
    doctor,
    encode,
    highlevel,
    humanoid,
    lowlevel,
    plan,
    plot,
    run,
    sample,
    train,
)

app = typer.Typer(
    name="mocapkit",
    help=(
        "Motion-capture datasets and latent-space-prior pretraining for the V2020 CMU humanoid.\n\n"
        "Example: mocapkit quickstart --out runs/quickstart"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"mocapkit {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Motion-capture datasets and latent-space-prior pretraining for the V2020 CMU humanoid."""


app.command("convert")(convert.convert)
app.command("merge")(convert.merge)
app.command("inspect")(datasets.inspect)
app.command("validate")(datasets.validate)
app.command("export")(datasets.export)
app.command("plot")(plot.plot)
app.command("compare")(plot.compare)
app.command("doctor")(doctor.doctor)
app.add_typer(d4rl.app, name="d4rl")
app.add_typer(train.app, name="train")
train.app.command("lowlevel")(lowlevel.train_lowlevel)
train.app.command("antgoal")(antgoal.train_antgoal)
train.app.command("bc")(d4rl.train_bc)
train.app.command("highlevel")(highlevel.train_highlevel)
app.command("rollout")(highlevel.rollout)
app.command("lowlevel-report")(lowlevel.lowlevel_report)
app.command("encode")(encode.encode)
app.command("sample")(sample.sample)
app.command("plan")(plan.plan)
app.add_typer(run.app, name="run")
app.command("quickstart")(humanoid.quickstart)


def main() -> None:
    """Console-script entry point: OpenMP configured for the thread rule (`mocapkit.threads`),
    Ctrl-C / SIGTERM stop any command within 2 s (`mocapkit.interrupts`)."""
    from mocapkit import interrupts, threads

    threads.configure_openmp()  # before anything imports torch
    interrupts.install()
    try:
        app()
        code = 0
    except SystemExit as exit:
        if exit.code is None or isinstance(exit.code, int):
            code = exit.code or 0
        else:
            print(exit.code, file=sys.stderr)
            code = 1
    interrupts.exit_process(code)


if __name__ == "__main__":
    main()
