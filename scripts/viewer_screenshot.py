"""The README's screenshot of the episode viewer (``docs/viewer.png``).

    python scripts/viewer_screenshot.py            # writes docs/viewer.png

Runs ``vlmagent zeroshot --env fetch --episodes 3 --html runs/viewer/report.html`` (the
bundled model, 224x224 frames), opens the page in headless Chromium with
:func:`vlmagent.viewer.browse` (what ``tests/test_viewer.py``'s browser test drives),
presses the right arrow once, and saves what the browser shows then. Needs Chromium
(Debian: ``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png")
    parser.add_argument("--html", type=Path, default=ROOT / "runs" / "viewer" / "report.html")
    parser.add_argument("--env", default="fetch")
    args = parser.parse_args()

    from vlmagent.viewer import browse, image_is_blank

    args.html.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "vlmagent", "zeroshot", "--env", args.env, "--episodes", "3",
           "--html", str(args.html), "--out", str(args.html.parent / "result")]
    print("+ vlmagent " + " ".join(cmd[3:]))
    subprocess.run(cmd, check=True)
    views = browse(args.html, keys=["ArrowRight"], width=1280, height=820)
    after = views[-1]
    if len(after.visible) != 1 or image_is_blank(after.screenshot, after.image_box):
        sys.exit(f"the page did not render as expected: visible steps {after.visible}, "
                 f"image box {after.image_box}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(after.screenshot)
    print(f"{args.out}: {after.position} ({len(after.screenshot):,} bytes); page "
          f"{args.html.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
