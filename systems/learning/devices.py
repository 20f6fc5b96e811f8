"""Where a network trains: ``"auto"`` (CUDA where present, else the CPU), ``"cpu"``,
``"cuda"`` or ``"cuda:N"``. Training moves the network there and hands it back on the CPU,
where the loop's systems run it; the CPU is the reference the published figures come from."""

import torch

DEVICE_NAMES = ("auto", "cpu", "cuda", "cuda:N")


def resolve_device(name: str, owner: str = "device") -> torch.device:
    """The torch device ``name`` stands for; raises ValueError naming ``owner`` when it is not
    one of ``DEVICE_NAMES`` or names a CUDA device this machine does not have."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    kind, _, index = name.partition(":")
    if kind != "cuda" or (index and not index.isdigit()):
        raise ValueError(f"{owner} must be one of {', '.join(DEVICE_NAMES)}; got {name!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"{owner} is {name!r}, but this machine has no CUDA device")
    device = torch.device(name)
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(
            f"{owner} is {name!r}, but this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    return device


def device_key(name: str) -> str:
    """What a cache key records of ``name``: the device it resolves to here (``"auto"`` is a
    different device on different machines, and so a different result)."""
    return str(resolve_device(name))


def random_devices(device: torch.device) -> list[int]:
    """The CUDA devices whose generator a seeded fit on ``device`` forks (none on the CPU)."""
    if device.type != "cuda":
        return []
    return [device.index if device.index is not None else torch.cuda.current_device()]
