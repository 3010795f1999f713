"""`load_benchmark("paper/video_push")`: a benchmark script (`benchmarks/<name>.py`) imported as a module
for tests, once, and registered in `sys.modules` first (as `<file>_bench`), since its dataclasses look
their module up."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_benchmark(name: str):
    key = f"{Path(name).name}_bench"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[key]
            raise
    return sys.modules[key]
