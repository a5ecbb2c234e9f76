"""web/: the static participant and experimenter pages (plain HTML/JS/CSS, no build step)."""

from pathlib import Path

WEB_DIR = Path(__file__).resolve().parent
"""Where the pages are, installed or in a checkout: the one definition the server serves from."""
