"""Build every C++ kernel now and say which are in use: ``python -m bpp.kernels``."""

from __future__ import annotations

import sys

from bpp.kernels import available_kernels, load


def main() -> int:
    status = {name: load(name) for name in available_kernels()}
    for name, ok in status.items():
        print(f"bpp kernel {name}: {'built' if ok else 'unavailable (pure-torch path in use)'}")
    return 0 if all(status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
