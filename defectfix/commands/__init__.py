"""Extra CLI commands, one module per feature (bench, export-onnx, serve, batch, ...).

Every module here defines ``register(app: typer.Typer) -> None``; :mod:`defectfix.cli` calls it
for each module it finds, so a feature adds its commands without editing the CLI core. Keep the
module's top level light (import heavy libraries inside the command functions): every CLI call
imports every command module.
"""
