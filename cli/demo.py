"""``reloc demo``: the whole job on a synthetic sequence, no download."""

from __future__ import annotations

from pathlib import Path

import click

from reloc.cli.commands import _quiet, verbosity_options
from reloc.cli.evaluate import format_table
from reloc.cli.main import cli, progress_bar


@cli.command("demo")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("reloc-demo"),
              show_default=True, help="Folder the demo owns (replaced on the next run).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the synthetic scene and camera path.")
@click.option("--frames", type=click.IntRange(min=10, max=2000), default=100, show_default=True,
              help="Frames of the synthetic sequence (every 5th is a query).")
@click.option("--retrieval", type=click.Choice(["index", "exact"]), default="index",
              show_default=True, help="Candidate retrieval of the queries.")
@click.option("--json", "as_json", is_flag=True,
              help="Print summary.json to stdout instead of the table.")
@verbosity_options
def demo_cmd(out_dir, seed, frames, retrieval, as_json):
    """Synthesize a sequence, map it with every 5th frame held out, evaluate the held-out
    frames and write a report: the whole job on a fresh machine, no download."""
    from reloc.evaluation.report import summary_json
    from reloc.localization.localize import LocalizeConfig
    from reloc.synth.demo import run_demo

    quiet = _quiet()

    def notify(text: str) -> None:
        if not quiet:
            click.echo(f"demo: {text}", err=True)

    with progress_bar(not quiet, desc="demo") as wrap:
        demo = run_demo(out_dir, seed=seed, n_frames=frames,
                        config=LocalizeConfig(retrieval=retrieval), progress=wrap,
                        notify=notify)
    if as_json:
        click.echo(summary_json(demo.result), nl=False)
        return
    if quiet:
        return
    click.echo(f"{'sequence':<15}{demo.sequence_dir}")
    click.echo(f"{'map':<15}{demo.map_path} ({demo.result.summary['map']['n_frames']} "
               f"frames mapped, {demo.result.summary['map']['n_heldout']} held out)")
    click.echo(format_table(demo.result.summary, demo.report_dir))
    click.echo(f"{'time':<15}{demo.seconds:.1f} s")
