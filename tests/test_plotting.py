"""Figures are written without pyplot: a caller's matplotlib backend and pyplot state are left alone."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_writing_figures_leaves_the_callers_backend_and_imports_no_pyplot(tmp_path):
    code = textwrap.dedent(
        f"""
        import sys
        import matplotlib
        matplotlib.use("svg")  # the caller's choice
        from pathlib import Path
        from marvl_envs.policy_eval import write_report
        results = {{"a": {{"success_rate": 0.5, "mean_r_vlm": 0.1}}}}
        write_report(results, "MARVL-x-v0", Path("m.zip"), Path({str(tmp_path)!r}))
        print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["svg", "False"]
    png = (tmp_path / "camera_eval.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 5000  # a real picture, not an empty canvas
