"""`salsa`: simulate, replay, evaluate, demo, play, train.

Each command is a thin wrapper: it parses options, configures logging and calls library code.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="salsa_ros: LiDAR loop closure with SALSA place recognition (ROS-free tools).",
)


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="debug logging")) -> None:
    _setup_logging(verbose)


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", help="output folder (bag, ground_truth.tum, revisits.csv)"),
    preset: str = typer.Option("demo", help="scenario preset: demo, corridor, ..."),
    seed: Optional[int] = typer.Option(None, help="world and route seed (default: the preset's)"),
    storage: str = typer.Option("mcap", help="bag storage: mcap or sqlite3"),
) -> None:
    """Simulate a LiDAR drive and write it as a ROS 2 bag with ground truth."""
    from salsa_core.cli.commands import run_simulate

    _guard(lambda: run_simulate(out, preset, seed, storage))


@app.command()
def replay(
    bag: Path = typer.Argument(..., help="ROS 2 bag folder or file (sqlite3 or MCAP)"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    topic: str = typer.Option("/points", help="PointCloud2 topic"),
    reference: Optional[Path] = typer.Option(None, help="reference trajectory (TUM) for ATE/RPE and loop precision/recall"),
    config: Optional[Path] = typer.Option(None, help="pipeline YAML (see config/pipeline.yaml)"),
    descriptor: Optional[str] = typer.Option(None, help="override the descriptor: scan_context or salsa"),
    stamp_reference: Optional[str] = typer.Option(
        None, help="what the clouds' header stamps mark: sweep_end (default) or sweep_start (salsa simulate, Ouster)"
    ),
) -> None:
    """Run the loop-closure pipeline over a bag as fast as it goes and write every result."""
    from salsa_core.cli.commands import print_summary, run_replay

    summary = _guard(lambda: run_replay(bag, out, topic, reference, config, descriptor, stamp_reference))
    print_summary(summary, out)


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="output folder"),
    descriptor: Optional[str] = typer.Option(None, help="override the descriptor: scan_context or salsa"),
    seed: Optional[int] = typer.Option(None, help="simulation seed (default: the demo preset's)"),
) -> None:
    """Simulate the built-in drive with revisits, replay it, evaluate it, print a summary."""
    from salsa_core.cli.commands import print_summary, run_demo

    summary = _guard(lambda: run_demo(out, descriptor, seed))
    print_summary(summary, out)


def _guard(action):
    """Turn the library's clear errors (bad files, bad values) into a message and exit code 2."""
    try:
        return action()
    except (OSError, ValueError) as error:
        _fail(str(error))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
