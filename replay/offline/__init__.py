"""What runs offline, on a desk or a cluster: the replay check, what-ifs, identification,
tuning and its candidates, sweeps, reports, batches, benchmarks and the paper's figures.

May import :mod:`replay.log` and :mod:`replay.vehicle`; nothing imports it but ``tools``."""

__all__: list[str] = []
