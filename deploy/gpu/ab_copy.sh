#!/usr/bin/env bash
# Put the worker/ package of a git revision in ab/NAME, for deploy/gpu/ab.sh to
# run beside the working tree (ab/ is left untracked, so the device call takes it):
#   bash deploy/gpu/ab_copy.sh ce6a550 measured   ->   VARIANTS="ab/measured ." bash deploy/gpu/ab.sh
set -eu
rev=${1:?usage: ab_copy.sh REVISION NAME}
name=${2:?usage: ab_copy.sh REVISION NAME}
cd "$(git rev-parse --show-toplevel)"
git rev-parse --verify --quiet "$rev^{commit}" > /dev/null || { echo "ab_copy.sh: no revision $rev" >&2; exit 2; }
dest="ab/$name"
rm -rf "$dest"
git ls-tree -r --name-only "$rev" -- worker | while read -r f; do
  mkdir -p "$dest/$(dirname "$f")"
  git show "$rev:$f" > "$dest/$f"
done
echo "$dest: worker/ of $(git rev-parse --short "$rev") ($(find "$dest" -name '*.py' | wc -l) files)"
