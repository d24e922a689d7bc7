"""The application: config -> built objects -> task -> tracker (run.py's `cli` and Hydra's main call into it)."""
