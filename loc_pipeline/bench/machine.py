"""What a benchmark runs on: the device checked, synchronized, and described for the record."""
from __future__ import annotations

import os
import platform
from pathlib import Path

import cv2
import torch


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def machine(device: torch.device) -> dict:
    """What the numbers were measured on."""
    info = {"cpu": platform.processor() or "unknown", "logical_cpus": os.cpu_count(), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "device": str(device), "python": platform.python_version(),
            "opencv": cv2.__version__, "platform": platform.platform()}
    try:
        text = Path("/proc/cpuinfo").read_text()
        fields = [line.split(":", 1) for line in text.splitlines() if ":" in line]
        values = {k.strip(): v.strip() for k, v in fields}
        info["cpu"] = values.get("model name", info["cpu"])
        info["cores_per_socket"] = int(values["cpu cores"]) if "cpu cores" in values else None
        info["flags_avx512f"] = "avx512f" in values.get("flags", "").split()
    except OSError:
        pass
    try:
        import pycolmap
        info["pycolmap"] = pycolmap.__version__
    except ImportError:
        info["pycolmap"] = None
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    info["load_average"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return info
