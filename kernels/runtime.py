"""Warp start-up shared by every kernel module: initialise once, quietly; pick a device."""

import warp as wp

_initialised = False


def init_warp() -> None:
    """Initialise Warp once, without its start-up banner (called lazily by every entry point)."""
    global _initialised
    if not _initialised:
        wp.config.quiet = True
        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        _initialised = True


def default_device() -> str:
    """ "cuda:0" when a CUDA device exists, else "cpu"."""
    init_warp()
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
