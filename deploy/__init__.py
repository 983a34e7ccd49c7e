"""The rig as data: the default whisker array, rig profiles, zenoh configs and systemd units,
installed with the package so any install finds them (importlib.resources)."""
