"""Debian's headless chromium, as the tests marked `browser` start it (nothing downloads a browser)."""

CHROMIUM = "/usr/bin/chromium"
# Without the networking flags it keeps trying to reach hosts that a closed network refuses.
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
