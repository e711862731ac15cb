"""``python -m dad_hil`` runs the CLI."""

from dad_hil.cli import run

run()
