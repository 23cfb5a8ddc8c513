#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter (3.12 preferred: the stack is measured on it):
# PATH first, then pyenv's builds.
# A pyenv shim on PATH that fails without PYENV_VERSION is skipped because each
# candidate is run, not just found.
set -u
ok() { "$1" -c 'import sys, venv; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }
for name in python3.12 python3.13 python3 python; do
  p=$(command -v "$name" 2>/dev/null) && ok "$p" && { echo "$p"; exit 0; }
done
root=$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")
for p in $(ls -d "$root"/versions/3.1[2-9]*/bin/python3.1[2-9] 2>/dev/null | sort -V); do
  ok "$p" && { echo "$p"; exit 0; }
done
echo "find_python: no Python >= 3.12 found on PATH or in pyenv ($root/versions)" >&2
exit 1
