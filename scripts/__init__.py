"""User tools: `python -m scripts.<tool>` from the repository root (scoreboard, preview_pairs, exp_table)."""
