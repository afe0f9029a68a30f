"""CLI commands: each module registers one subcommand (see teleop_jax/cli.py)."""
