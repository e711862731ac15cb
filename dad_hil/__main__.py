"""``python -m dad_hil`` runs the CLI."""

from dad_hil.entry import run

if __name__ == "__main__":
    run()
