"""Built-in robot descriptions (TOML DH tables), installed with the package.

- ``ur5``: Universal Robots UR5, from its published standard DH parameters.
- ``three-axis``: the three-axis robot of the paper's Table II (modified DH).
"""
