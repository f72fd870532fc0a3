#!/usr/bin/env bash
# Here, around a GPU call: what the call would send, and tracked files it does not need taken
# out of what travels for that call (a device call sends the tracked and the untracked,
# not-ignored files plus what it carries, at most 64 MiB = 67,108,864 bytes).
#   bash scripts/gpu_tree.sh size [CARRIED ...]   bytes of the tree + the carried paths
#   bash scripts/gpu_tree.sh hide PATH ...          untrack PATHs (index only: the files stay
#                                                   here) and ignore them in .git/info/exclude
#   bash scripts/gpu_tree.sh restore                track them again, as HEAD has them
# e.g. a training call that carries its 21-MB state does not need the DON weights:
#   bash scripts/gpu_tree.sh hide ndfjax/weights/don ndfjax/weights/occnet_rich
#   (the call)  ;  bash scripts/gpu_tree.sh restore
# Between hide and restore, commit nothing: the index shows the hidden files as deleted.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
exclude=.git/info/exclude
hidden=.git/gpu_tree_hidden  # the paths hidden, one a line (gitignore has no trailing comments)
case "${1:-}" in
  size)
    shift
    tree=$( { git ls-files; git ls-files --others --exclude-standard; } | sort -u |
      while IFS= read -r f; do [ -f "$f" ] && stat -c %s "$f"; done | awk '{s += $1} END {print s + 0}')
    carried=0
    for c in "$@"; do carried=$(( carried + $(du -sb "$c" | cut -f1) )); done
    total=$(( tree + carried ))
    echo "tree $tree + carried $carried = $total bytes of 67108864 ($(( 67108864 - total )) left)"
    [ "$total" -le 67108864 ] ;;
  hide)
    shift
    [ "$#" -gt 0 ] || { echo "hide what? name the paths" >&2; exit 2; }
    git rm -r -q --cached -- "$@"
    for p in "$@"; do echo "/${p%/}" >> "$exclude"; echo "${p%/}" >> "$hidden"; done
    echo "hidden from the next call: $*; afterwards: bash scripts/gpu_tree.sh restore" ;;
  restore)
    [ -s "$hidden" ] || { echo "nothing hidden"; exit 0; }
    paths=$(cat "$hidden")
    for p in $paths; do grep -vxF "/$p" "$exclude" > "$exclude.tmp" || true; mv "$exclude.tmp" "$exclude"; done
    rm -f "$hidden"
    # shellcheck disable=SC2086
    git reset -q HEAD -- $paths
    echo "tracked again: $paths" ;;
  *) echo "usage: bash scripts/gpu_tree.sh size [CARRIED ...] | hide PATH ... | restore" >&2; exit 2 ;;
esac
