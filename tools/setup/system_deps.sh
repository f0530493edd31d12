#!/usr/bin/env bash
# System libraries the Python wheels need. open3d's Linux wheels link libusb-1.0.
set -eu
missing=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1\.0\.so' || missing+=(libusb-1.0-0)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing system packages: ${missing[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
else
  echo "missing system packages: ${missing[*]}" >&2
  echo "install them first, e.g.: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
