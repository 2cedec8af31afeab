"""`mocapkit doctor`: versions and live compatibility checks of this installation."""

from __future__ import annotations

import json

import typer
from rich.table import Table

from mocapkit.cli.common import EXIT_OK, EXIT_REJECTED, command, console


@command()
def doctor(
    as_json: bool = typer.Option(False, "--json", help="Print the results as one JSON object."),
) -> None:
    """Check the installation: package versions, torch threads/CUDA, and that dm_control's
    mocap loader + tracking task, FrankaKitchen-v1 and AntMaze v4 construct and step.

    Exit 0 when every required check is OK, 1 otherwise.

    Example: mocapkit doctor
    """
    from mocapkit import __version__
    from mocapkit.doctor import run_all

    with console.status("running checks (dm_control, Kitchen, AntMaze)..."):
        results = run_all()
    ok = all(r.ok for r in results if r.required)
    if as_json:
        typer.echo(json.dumps({"ok": ok, "mocapkit": __version__,
                               "checks": [vars(r) for r in results]}, indent=1))
    else:
        table = Table(title=f"mocapkit {__version__} doctor", show_lines=False)
        table.add_column("check")
        table.add_column("status")
        table.add_column("detail", overflow="fold")
        for result in results:
            status = ("[green]OK[/]" if result.ok else
                      "[yellow]absent[/]" if not result.required else "[bold red]FAILED[/]")
            table.add_row(result.name, status, result.detail)
        console.print(table)
        console.print("[green]all required checks OK[/]" if ok
                      else "[bold red]some required checks FAILED[/]")
    raise typer.Exit(EXIT_OK if ok else EXIT_REJECTED)
