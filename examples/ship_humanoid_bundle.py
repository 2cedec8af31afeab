"""Write the humanoid bundle that ``shipped`` names: a controller, its VAE and a prior.

    python examples/ship_humanoid_bundle.py runs/lowlevel runs/dm_vae runs/dm_prior \\
        --commands runs/ship_commands.txt --out mocapkit/assets/humanoid

The three runs must be finished and belong together (the controller and the prior both trained
on the VAE's latents); ``--commands`` is the text of command.txt, the exact commands that made
them. Prints every file's size and refuses a bundle over ``--max-mb`` (the issue's 15 MB).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from mocapkit.bundle import write_bundle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for kind in ("lowlevel", "vae", "prior"):
        parser.add_argument(kind, type=Path, help=f"the finished {kind} run")
    parser.add_argument("--commands", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True, help="a new folder")
    parser.add_argument("--max-mb", type=float, default=15.0)
    args = parser.parse_args()
    sizes = write_bundle(args.lowlevel, args.vae, args.prior, args.out,
                         args.commands.read_text())
    for name, size in sizes.items():
        print(f"{size / 1e6:8.2f} MB  {name}")
    total = sum(sizes.values()) / 1e6
    print(f"{total:8.2f} MB  in all")
    if total > args.max_mb:
        shutil.rmtree(args.out)
        raise SystemExit(f"the bundle is {total:.1f} MB, over --max-mb {args.max_mb}: removed")


if __name__ == "__main__":
    main()
