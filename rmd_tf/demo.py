"""`rmd-demo`: the whole pipeline on embedded synthetic and real data (not built yet)."""

import sys


def run() -> None:
    """Entry point of `rmd-demo`."""
    print(
        "rmd-demo is not built yet: the demo pipeline (synthetic workspace, preprocessing, "
        "training, export, evaluation) lands with a later issue. The foundation is tested: "
        'run `pip install ".[cpu,test]" && python -m pytest`.',
        file=sys.stderr,
    )
    sys.exit(2)


if __name__ == "__main__":
    run()
