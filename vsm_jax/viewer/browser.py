"""The viewer in a real browser, headless: Debian's `chromium` driven by `playwright` through
the system browser's executable (no browser download). The browser test and
`make screenshots` share these functions, so the README's pictures come from the code the
test checks.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from pathlib import Path

import numpy as np

# Software WebGL (SwiftShader through ANGLE): no GPU on a CI machine.
CHROMIUM_ARGS = (
    "--headless=new",
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
)
VIEWPORT = (1280, 800)


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser"):
        p = shutil.which(name)
        if p:
            return p
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


def unavailable() -> str | None:
    """Why the browser cannot run here (None when it can)."""
    if chromium_path() is None:
        return "no chromium executable (Debian: apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed (pip install -e '.[dev]')"
    return None


@contextlib.contextmanager
def open_page(url: str, viewport=VIEWPORT, timeout_s: float = 60.0):
    """A page of the viewer at `url`, its WebGL canvas up and notifications dismissed."""
    from playwright.sync_api import sync_playwright

    why = unavailable()
    if why:
        raise RuntimeError(why)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(
                viewport={"width": viewport[0], "height": viewport[1]}, device_scale_factor=1
            )
            page.set_default_timeout(timeout_s * 1000)
            page.goto(url)
            page.wait_for_selector("canvas", state="visible")
            page.get_by_text("Connected").first.wait_for()
            # viser warns about software WebGL a moment after the first frames: wait for it
            with contextlib.suppress(Exception):
                page.wait_for_selector(".mantine-Notification-closeButton", timeout=10000)
            dismiss_notifications(page)
            yield page
        finally:
            browser.close()


def dismiss_notifications(page) -> None:
    """Closes viser's toasts (e.g. its 'software WebGL' notice) so they hide no scene pixels."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        # a synthetic click: the toast never counts as "stable" for a pointer click
        with contextlib.suppress(Exception):
            button.dispatch_event("click", timeout=2000)


def _canvas(page):
    """The scene's canvas: the largest one on the page."""
    boxes = [(c, c.bounding_box()) for c in page.locator("canvas").all()]
    boxes = [(c, b) for c, b in boxes if b]
    return max(boxes, key=lambda cb: cb[1]["width"] * cb[1]["height"])[0]


def decode_png(blob: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"))


def canvas_image(page) -> np.ndarray:
    """The scene canvas as the user sees it, (H, W, 3) uint8."""
    return decode_png(_canvas(page).screenshot())


def settled_image(viewer, page, timeout_s: float = 120.0, max_tries: int = 20) -> np.ndarray:
    """The canvas once the viewer has finished its jobs and two captures agree (the browser
    has drawn what the server sent)."""
    viewer.wait_idle(timeout_s)
    dismiss_notifications(page)
    prev = None
    for _ in range(max_tries):
        time.sleep(0.5)
        img = canvas_image(page)
        if prev is not None and np.array_equal(img, prev):
            return img
        prev = img
    return prev


def open_tab(page, name: str) -> None:
    page.get_by_role("tab", name=name).click()
    time.sleep(0.3)


def press_slider(page, label: str, key: str, times: int = 1) -> None:
    """Moves the slider whose label starts with `label` with the keyboard (End, Home,
    ArrowRight, ...), as a user would."""
    thumb = _slider_thumb(page, label)
    thumb.focus()
    for _ in range(times):
        thumb.press(key)


def _slider_thumb(page, label: str):
    # A slider's label is the first text up its ancestors that is not one of its numbers.
    js = (
        "(el) => { let n = el; for (let k = 0; k < 10 && n; k++) { n = n.parentElement;"
        " if (!n || !n.innerText) continue; const words = n.innerText.split('\\n')"
        ".map(s => s.trim()).filter(s => s.length && isNaN(Number(s)));"
        " if (words.length) return words[0]; } return ''; }"
    )
    thumbs = page.get_by_role("slider")
    for i in range(thumbs.count()):
        if thumbs.nth(i).evaluate(js).startswith(label):
            return thumbs.nth(i)
    raise ValueError(f"no slider labelled {label!r} on the page")


def click_button(page, name: str) -> None:
    page.get_by_role("button", name=name).click()


def tick(page, label: str) -> None:
    """Clicks the checkbox labelled `label`."""
    page.get_by_label(label, exact=True).click()
    time.sleep(0.2)


def choose(page, label: str, option: str) -> None:
    """Picks `option` in the dropdown labelled `label`."""
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()
    time.sleep(0.2)


def client_camera(viewer) -> dict:
    """The browser's view as the viewer knows it: pose (OpenCV axes), vertical fov, size."""
    clients = list(viewer.server.get_clients().values())
    if not clients:
        raise RuntimeError("no browser is connected to the viewer")
    cam = clients[-1].camera
    return {
        "position": np.asarray(cam.position, np.float64),
        "wxyz": np.asarray(cam.wxyz, np.float64),
        "fov": float(cam.fov),
        "width": int(cam.image_width),
        "height": int(cam.image_height),
    }


def wait_text(page, text: str, timeout_s: float = 120.0) -> str:
    """Waits until `text` appears on the page; returns the inner text of the element."""
    loc = page.get_by_text(text).first
    loc.wait_for(timeout=timeout_s * 1000)
    return loc.inner_text()


def panel_screenshots(viewer, out_dir: str | Path, pose=None, timeout_s: float = 600.0) -> dict:
    """One PNG per panel of the running viewer, driven through the page like a user:
    body (at `pose`), cameras (frusta and a dataset cloud), plan (Task 3 with the cube),
    damage (a stuck wrist detected, identified, recovered) and export. Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    with open_page(viewer.url) as page:
        open_tab(page, "Cameras")
        tick(page, "camera frusta")
        if viewer.dataset is not None:
            tick(page, "fused cloud")
            tick(page, "normals")
        viewer.look((1.55, -1.75, 1.35), (0.0, 0.0, 0.3))
        settled_image(viewer, page, timeout_s)
        paths["cameras"] = _shot(page, out / "viewer-cameras.png")
        tick(page, "camera frusta")
        if viewer.dataset is not None:
            tick(page, "fused cloud")
            tick(page, "normals")
        viewer.look_home()
        if pose is not None:
            viewer.set_pose(pose)

        open_tab(page, "Plan")
        tick(page, "target and gizmo")  # the body panel shows the body alone
        open_tab(page, "Body")
        settled_image(viewer, page, timeout_s)
        paths["body"] = _shot(page, out / "viewer-body.png")
        open_tab(page, "Plan")
        tick(page, "target and gizmo")
        choose(page, "task", "avoid")
        click_button(page, "Plan")
        wait_text(page, "true distance (MuJoCo)", timeout_s)
        viewer.look(*side_view(viewer.last["plan"]["target"]))
        settled_image(viewer, page, timeout_s)
        paths["plan"] = _shot(page, out / "viewer-plan.png")
        viewer.look_home()

        open_tab(page, "Damage")
        click_button(page, "Run detect / identify / recover")
        wait_text(page, "in all", timeout_s)
        settled_image(viewer, page, timeout_s)
        paths["damage"] = _shot(page, out / "viewer-damage.png")

        for layer in (
            "observed cloud",
            "belief before recovery",
            "belief after recovery",
            "true changed body",
        ):
            tick(page, layer)
        open_tab(page, "Body")
        tick(page, "learned surface")
        tick(page, "true robot (MuJoCo)")
        open_tab(page, "Export")
        click_button(page, "Screenshot (.png)")
        wait_text(page, " px", timeout_s)
        click_button(page, "Download mesh (.ply)")
        wait_text(page, "bytes", timeout_s)
        settled_image(viewer, page, timeout_s)
        paths["export"] = _shot(page, out / "viewer-export.png")
    return paths


def side_view(target, distance: float = 0.95, height: float = 0.65):
    """(camera position, look-at) beside the arm reaching from the base to `target`, so the
    reach is seen across rather than along."""
    t = np.asarray(target, np.float64)
    d = t[:2] / max(np.linalg.norm(t[:2]), 1e-9)
    mid = 0.5 * t[:2]
    side = np.array([-d[1], d[0]])
    return (*(mid + distance * side), height), (*mid, 0.3)


def _shot(page, path: Path) -> Path:
    from PIL import Image

    dismiss_notifications(page)
    time.sleep(0.3)
    img = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    # 256 colours: a third of the bytes for pictures kept in the repository
    img.quantize(256, Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
    return path
