"""The one-command demo: both services as processes, driven as an operator would."""
