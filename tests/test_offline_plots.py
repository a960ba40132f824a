"""`dvc plots show` works offline: the repository's template (.dvc/plots/offline.html) inlines Vega,
and headless Chromium, in a network namespace with loopback alone, draws the curves from it.

DVC's own page (the control) loads Vega from a CDN: in the same namespace it stays blank.
"""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_pipeline_e2e import copy_repository  # noqa: E402

pytestmark = pytest.mark.slow
TEMPLATE = ROOT / ".dvc" / "plots" / "offline.html"
WORKSPACE_PURPLE = np.array([148, 93, 214])  # the colour DVC gives the workspace revision's lines
# Chromium's own background services (component updater, clock): never the page's requests
BROWSER_SERVICES = re.compile(r"^https?://([\w-]+\.)*(google\.com|googleapis\.com|gvt1\.com)/")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-default-apps", "--window-size=1300,1400", "--virtual-time-budget=15000"]


def test_the_template_inlines_vega_and_links_nothing():
    html = TEMPLATE.read_text()
    assert "{plot_divs}" in html  # DVC's placeholder for the plots
    markup = re.sub(r"<script>.*?</script>", "<script></script>", html, flags=re.S)  # the page, not the libraries
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=", markup), "the template must not load anything"
    for library in ("vega@5", "vega-lite@5", "vega-embed@6"):
        assert f"<!-- {library}" in html
    config = subprocess.run([sys.executable, "-m", "dvc", "config", "plots.html_template"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout.strip()
    assert (ROOT / ".dvc" / config).resolve() == TEMPLATE.resolve()


def _chromium() -> str:
    if os.geteuid() != 0 or not shutil.which("unshare"):
        pytest.skip("needs root for a network namespace (unshare -n)")
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    assert found, "no chromium: `make test` installs it (bash .ci/system-deps.sh --test, as root)"
    return found


def _show_offline(chromium: str, repo: Path, out: Path) -> tuple[int, list[str], str]:
    """`dvc plots show` in ``repo``, the page screenshotted offline: (purple pixels, URLs requested, html)."""
    subprocess.run([sys.executable, "-m", "dvc", "plots", "show", "-o", str(out)], cwd=repo, check=True,
                   capture_output=True, text=True)
    page, shot, netlog = out / "index.html", out / "page.png", out / "netlog.json"
    browse = " ".join([chromium, *CHROMIUM_FLAGS, f"--log-net-log={netlog}", f"--screenshot={shot}", page.as_uri()])
    subprocess.run(["unshare", "-n", "sh", "-c", f"ip link set lo up; exec {browse}"], check=True,
                   capture_output=True, text=True, timeout=120)
    image = cv2.imread(str(shot))[:, :, ::-1].astype(int)
    purple = int((np.abs(image - WORKSPACE_PURPLE).sum(-1) < 60).sum())
    urls = sorted(set(re.findall(r'"url":"([^"]+)"', netlog.read_text())))
    return purple, urls, page.read_text()


def test_dvc_plots_show_draws_the_curves_in_a_browser_without_network(tmp_path):
    chromium = _chromium()
    repo = tmp_path / "repo"
    repo.mkdir()
    copy_repository(repo)  # the committed plot data: metrics/plots/*.json, dvclive/plots/
    purple, urls, html = _show_offline(chromium, repo, tmp_path / "offline")
    page_requests = [u for u in urls if not u.startswith("file://") and not BROWSER_SERVICES.match(u)]
    assert page_requests == [], page_requests
    assert html.count("vegaEmbed(") >= 3  # dvc.yaml's three plots and the training curves
    print(f"offline page: {purple} px of curves, screenshot {tmp_path / 'offline' / 'page.png'}")
    assert purple > 5000

    # the control: DVC's own page (no template) needs the CDN, and offline it draws nothing
    config = repo / ".dvc" / "config"
    config.write_text(re.sub(r"\[plots\][^\[]*", "", config.read_text()))
    blank, control_urls, control_html = _show_offline(chromium, repo, tmp_path / "cdn")
    assert "cdn.jsdelivr.net" in control_html and any("cdn.jsdelivr.net" in u for u in control_urls)
    assert blank < purple / 100, (blank, purple)
