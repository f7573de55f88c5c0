"""Fails when the repository narrates its own making instead of describing the project.

    python tools/check_words.py [PATH ...]        # default: the documented project folders

Scans text files for words of work periods, machines that were or were not handed out,
numbered runs and the people or programs that did the work, and prints FILE:LINE: WORD for
each hit; exits 1 if there is any. The list is explicit and matched on word boundaries, so
"agentic" or "calligraphy" do not count and "call" alone (a function call) is allowed.
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ["README.md", "docs", "vsm_jax", "experiments", "tests", "tools", "results"]
TEXT = {".py", ".md", ".txt", ".sh", ".json", ".jsonl", ".log", ".toml", ".cfg", ".yaml", ".yml"}
TEXT_NAMES = {"Makefile"}
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".ruff_cache", ".venv", ".git"}

ORDINALS = (
    r"first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth"
    r"|\d+(?:st|nd|rd|th)"
)
PERIOD = r"sessions?|periods?"
PATTERNS = [
    # a numbered work period: "the seventh session", "ninth call", "before the eighth"
    (rf"\b(?:{ORDINALS})\s+(?:{PERIOD})\b", "numbered work period"),
    (
        r"\b(?:third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth) calls?\b",
        "numbered call",
    ),
    (
        r"\bbefore the (?:first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth)\b",
        "numbered work period",
    ),
    # pytest's scope="session" is an API word, not a work period
    (r'(?<!scope=")(?<!scope=\')\bsessions?\b', "session"),
    (r"\b(?:earlier|previous|last|this|next|later|that) periods?\b", "work period"),
    # "call 3", "call3"; not "--steps-per-call 10" (an option) nor "first call 0.49 s"
    (r"(?<![-\w])calls? \d+(?![.\d])", "numbered call"),
    (r"\bcall\d+\b", "numbered call"),
    (r"\blent\b", "lent"),
    (r"\blend(?:s|ing)?\b", "lend"),
    (r"\bgpu-train-\d+\b", "dated folder name"),
    (r"\bgpu_(?:step\d*|call\d+|final|gaps|ship)\.sh\b", "dated script name"),
    (r"\bhelpers?\b", "helper"),
    (r"\bagents?\b", "agent"),
    (r"\bthe lead\b", "the lead"),
    (r"\bCEO\b", "CEO"),
    (
        r"\b(?:earlier|previous) (?:work|runs?|models?|revisions?|readings?|versions?|sessions?)\b",
        "earlier work",
    ),
    (r"\bwas not run in\b", "history"),
    (r"\bStatus and what is left\b", "history"),
]
COMPILED = [(re.compile(p, re.IGNORECASE), why) for p, why in PATTERNS]
# "helper" and "session" are words of the code's own domain in a few places; a line may opt
# out with this marker when the word means something else there.
ALLOW = "check-words: allow"


def files(paths):
    for p in paths:
        p = (ROOT / p) if not Path(p).is_absolute() else Path(p)
        if p.is_file():
            yield p
        elif p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and not (SKIP_DIRS & set(f.relative_to(ROOT).parts)):
                    if f.suffix in TEXT or f.name in TEXT_NAMES:
                        yield f


def scan(path):
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError):
        return
    for n, line in enumerate(text.splitlines(), 1):
        if ALLOW in line:
            continue
        for rx, why in COMPILED:
            m = rx.search(line)
            if m:
                yield n, m.group(0), why
                break


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    this = Path(__file__).resolve()
    hits = 0
    for f in files(argv or DEFAULT):
        if f.resolve() == this:
            continue  # the list of words itself
        for n, word, why in scan(f):
            rel = f.relative_to(ROOT) if f.is_relative_to(ROOT) else f
            print(f"{rel}:{n}: {word!r} ({why})")
            hits += 1
    if hits:
        print(f"check_words: {hits} line(s) narrate the project's making", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
