"""What every benchmark's PNG shares."""
from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: Path) -> None:
    """Lay out a Matplotlib figure, write it at 120 dpi and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
