#!/usr/bin/env bash
# Installs a CPU Vulkan device (Mesa lavapipe >= 24.3) so SAPIEN can build visuals and render.
# Debian 13 ships a recent enough Mesa; Debian 12 needs the bookworm-backports suite, whose source
# entry is derived from this machine's own configured Debian mirror (no host is hard-coded).
# Exit status: 0 when a Vulkan ICD is present afterwards, 1 otherwise (callers may then skip
# rendering). Safe to run repeatedly.
set -u
icd_present() { ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; }
if icd_present; then exit 0; fi
if ! command -v apt-get >/dev/null 2>&1 || [ "$(id -u)" != 0 ]; then
  echo "install-vulkan: need root and apt-get to install mesa-vulkan-drivers" >&2; exit 1
fi
. /etc/os-release
codename="${VERSION_CODENAME:-}"
target=()
if [ "$codename" = bookworm ]; then
  uri=""
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    uri=$(awk '/^URIs:/{u=$2} /^Suites:/{ if ($0 ~ /(^| )bookworm( |$)/ && u!="") {print u; exit} }' "$f")
    [ -n "$uri" ] && break
  done
  if [ -z "$uri" ] && [ -f /etc/apt/sources.list ]; then
    uri=$(awk '$1=="deb" && $3=="bookworm" {print $2; exit}' /etc/apt/sources.list)
  fi
  if [ -z "$uri" ]; then echo "install-vulkan: no Debian bookworm source configured" >&2; exit 1; fi
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
    "$uri" > /etc/apt/sources.list.d/srdp-bench-backports.sources
  target=(-t bookworm-backports)
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null 2>&1 || true
apt-get install -y -qq "${target[@]}" mesa-vulkan-drivers libvulkan1 >/dev/null 2>&1 || {
  echo "install-vulkan: apt-get could not install mesa-vulkan-drivers" >&2; exit 1; }
icd_present
