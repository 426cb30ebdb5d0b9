"""The ``polo`` command. Each module here adds its commands through ``register(tree)``."""

__all__ = [
    "approach_cmd", "bench_localize", "board", "calibrate", "channel_cmd", "common", "decode", "demo", "eval_cmd",
    "flash", "isar_cmd", "main", "record", "ros2_cmd", "run", "rx_eval", "sar_cmd", "usrp_args"
]
