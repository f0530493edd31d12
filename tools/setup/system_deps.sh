#!/usr/bin/env bash
# System packages the project needs from the OS:
# - libusb-1.0: open3d's Linux wheels link it (required);
# - chromium: the ground-station dashboard is tested in a real headless browser (optional: without
#   it, or with LARS_NO_BROWSER=1, the browser test skips and says why).
# As root with apt, missing ones are installed; otherwise setup stops for a missing required one.
set -eu
required=()
optional=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so' || required+=(libusb-1.0-0)
if [ -z "${LARS_NO_BROWSER:-}" ] && ! command -v chromium >/dev/null && [ ! -x /usr/bin/chromium ]; then
  optional+=(chromium)
fi
want=("${required[@]}" "${optional[@]}")
[ ${#want[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing system packages: ${want[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${want[@]}" >/dev/null
  exit 0
fi
if [ ${#optional[@]} -gt 0 ]; then
  echo "note: ${optional[*]} not installed; the browser test will be skipped (sudo apt-get install ${optional[*]})" >&2
fi
if [ ${#required[@]} -gt 0 ]; then
  echo "missing system packages: ${required[*]}" >&2
  echo "install them first, e.g.: sudo apt-get install ${required[*]}" >&2
  exit 1
fi
