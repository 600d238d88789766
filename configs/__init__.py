"""ml_collections configs, each with get_config(arg): read by path (`train.py --config configs/X.py:ARG`);
a package only so that they can share `configs.common`."""
