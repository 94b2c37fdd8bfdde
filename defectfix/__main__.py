"""``python -m defectfix`` runs the CLI."""

from .cli import main

main()
