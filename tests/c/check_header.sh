#!/usr/bin/env bash
# include/acg.h against the code and the built library:
#  1. the committed header is what cbindgen generates from src/bindings/capi.rs today (signatures,
#     struct layouts, enum values: any drift fails);
#  2. every function the header declares is exported by target/release/libacg.so and libacg.a, and
#     every exported acg_* function is declared;
#  3. a C file that includes the header and takes the address of every declared function compiles
#     and links against the .so (so the declarations resolve to real symbols).
set -euo pipefail
cd "$(dirname "$0")/../.."
lib=target/release/libacg.so
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

cbindgen --quiet --config cbindgen.toml --output "$tmp/acg.h" src/bindings/capi.rs
if ! diff -u include/acg.h "$tmp/acg.h"; then
  echo "include/acg.h is stale: run  cbindgen --config cbindgen.toml --output include/acg.h src/bindings/capi.rs" >&2
  exit 1
fi

# Declared functions: prototypes at the start of a line ending in ");".
grep -E '^[A-Za-z].*\bacg_[a-z0-9_]+\(.*\);$' include/acg.h | sed -E 's/.*\b(acg_[a-z0-9_]+)\(.*/\1/' | sort -u >"$tmp/declared"
nm -D --defined-only "$lib" | awk '$2 == "T" && $3 ~ /^acg_/ {print $3}' | sort -u >"$tmp/exported"
nm --defined-only target/release/libacg.a 2>/dev/null | awk '$2 == "T" && $3 ~ /^acg_/ {print $3}' | sort -u >"$tmp/static"
if [ ! -s "$tmp/declared" ]; then echo "no prototypes found in include/acg.h" >&2; exit 1; fi
diff -u "$tmp/declared" "$tmp/exported" || { echo "header and libacg.so exports differ" >&2; exit 1; }
diff -u "$tmp/declared" "$tmp/static" || { echo "header and libacg.a exports differ" >&2; exit 1; }

{
  echo '#include "acg.h"'
  echo '#include <stdio.h>'
  echo 'int main(void) {'
  echo '  void *fns[] = {'
  sed 's/.*/    (void *)\&&,/' "$tmp/declared"
  echo '  };'
  echo '  for (size_t i = 0; i < sizeof fns / sizeof fns[0]; i++) if (!fns[i]) return 1;'
  echo '  printf("%zu functions\n", sizeof fns / sizeof fns[0]);'
  echo '  return 0;'
  echo '}'
} >"$tmp/addr.c"
cc -std=c99 -Wall -Werror "$tmp/addr.c" -Iinclude -Ltarget/release -lacg -lm -o "$tmp/addr"
n="$(LD_LIBRARY_PATH=target/release "$tmp/addr")"
echo "include/acg.h: matches cbindgen's output; $n declared, all exported by libacg.so and libacg.a"
