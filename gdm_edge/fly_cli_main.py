"""``python -m gdm_edge.fly_cli_main`` runs gdm-fly (for environments without the console script)."""

from gdm_edge.fly_cli import cli

if __name__ == "__main__":
    cli()
