#!/usr/bin/env bash
# Install LARS on one host of the system.
#
#   sudo deploy/install.sh --role compute            # router + mapping + flight (compute host)
#   sudo deploy/install.sh --role vision             # vision (vision host)
#   sudo deploy/install.sh --role ground --gcs-role operator
#
# Options
#   --role vision|compute|ground   which host this is (required)
#   --prefix DIR      where the venv goes (default /opt/lars; the units run DIR/venv/bin/lars)
#   --etc DIR         config directory (default /etc/lars)
#   --root DIR        staging root: every path is written under DIR (an image, a test); no user is
#                     created and nothing is started; units are "enabled" by symlinks under DIR
#   --dry-run         print every step, change nothing
#   --no-venv         skip creating the venv and installing the package
#   --extras LIST     pip extras instead of the role's (vision: vision; compute: compute; ground: ground)
#   --insecure        plain-TCP Zenoh configs instead of mutual TLS + access control
#   --gcs-role observer|operator   ground station credentials (default observer: read-only)
#   --no-enable       install the units but do not enable them
#   --src DIR         the source tree (default: the repository this script is in)
#
# Existing files in the config directory are never overwritten (a changed default is installed
# next to it as FILE.new). TLS material is not made here: run on a trusted machine
#   python -m tools.certs --out tls --hosts compute,vision,ground-op,ground-obs
# and copy ca.pem plus this host's <host>.pem/<host>.key into <etc>/tls/.
set -euo pipefail

ROLE="" PREFIX="/opt/lars" ETC="/etc/lars" ROOT="" DRY=0 VENV=1 EXTRAS="" SECURE=1 GCS_ROLE="observer" ENABLE=1
SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SYSTEMD_DIR="/etc/systemd/system"
STATE_DIR="/var/lib/lars"

die() { echo "install.sh: $*" >&2; exit 2; }
say() { echo "install.sh: $*"; }

while [[ $# -gt 0 ]]; do
  case "$1" in
    --role) ROLE="${2:-}"; shift 2 ;;
    --prefix) PREFIX="${2:-}"; shift 2 ;;
    --etc) ETC="${2:-}"; shift 2 ;;
    --root) ROOT="${2:-}"; shift 2 ;;
    --dry-run) DRY=1; shift ;;
    --no-venv) VENV=0; shift ;;
    --extras) EXTRAS="${2:-}"; shift 2 ;;
    --insecure) SECURE=0; shift ;;
    --gcs-role) GCS_ROLE="${2:-}"; shift 2 ;;
    --no-enable) ENABLE=0; shift ;;
    --src) SRC="${2:-}"; shift 2 ;;
    -h|--help) sed -n '2,28p' "$0"; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done

case "$ROLE" in
  compute) UNITS=(lars-router lars-mapping lars-flight); CONFIGS=(router mapping flight)
           ZENOH=(router compute-client); TLS_HOST=compute ;;
  vision)  UNITS=(lars-vision); CONFIGS=(vision); ZENOH=(vision-client); TLS_HOST=vision ;;
  ground)  UNITS=(); CONFIGS=(monitor); ZENOH=(ground)
           case "$GCS_ROLE" in operator) TLS_HOST=ground-op ;; observer) TLS_HOST=ground-obs ;;
             *) die "--gcs-role must be observer or operator, not '$GCS_ROLE'" ;; esac ;;
  "") die "--role is required (vision, compute or ground)" ;;
  *) die "--role must be vision, compute or ground, not '$ROLE'" ;;
esac
[[ -n "$EXTRAS" ]] || EXTRAS="$ROLE"
[[ "$PREFIX" =~ ^/[A-Za-z0-9._/-]+$ && "$ETC" =~ ^/[A-Za-z0-9._/-]+$ ]] || die "--prefix and --etc must be absolute paths of letters, digits, . _ - /"
[[ -z "$ROOT" || "$ROOT" == /* ]] || die "--root must be an absolute path"
[[ -f "$SRC/pyproject.toml" && -d "$SRC/deploy" ]] || die "--src $SRC is not the LARS source tree"
[[ "$EXTRAS" =~ ^[A-Za-z0-9_,-]+$ ]] || die "--extras '$EXTRAS' must be a comma-separated list of names"

# ---- primitives: every change goes through these, so --dry-run and --root apply everywhere ----
R() { echo "${ROOT}$1"; }  # path as written on this machine
run() { if [[ $DRY -eq 1 ]]; then say "would run: $*"; else "$@"; fi; }

mkdir_() {  # mkdir_ MODE DIR
  if [[ $DRY -eq 1 ]]; then say "would create $2/ (mode $1)"; return; fi
  install -d -m "$1" "$(R "$2")"
}

# render SRC_FILE: the file with the default paths replaced by this install's
render() {
  sed -e "s#/etc/lars/#${ETC}/#g" -e "s#/opt/lars/#${PREFIX}/#g" "$1"
}

# put_config SRC_FILE DEST MODE: install a rendered file, never overwriting an existing one
put_config() {
  local src="$1" dest="$2" mode="$3" tmp
  tmp="$(mktemp)"
  render "$src" >"$tmp"
  if [[ -e "$(R "$dest")" ]]; then
    if cmp -s "$tmp" "$(R "$dest")"; then
      say "unchanged $dest"
    elif [[ $DRY -eq 1 ]]; then
      say "would keep $dest (exists) and write the new default as $dest.new"
    else
      install -m "$mode" "$tmp" "$(R "$dest").new"
      say "kept $dest (exists); new default in $dest.new"
    fi
  elif [[ $DRY -eq 1 ]]; then
    say "would install $dest (from ${src#"$SRC"/})"
  else
    install -m "$mode" "$tmp" "$(R "$dest")"
    say "installed $dest"
  fi
  rm -f "$tmp"
}

# put_unit NAME: units are ours, so they are replaced (the config files are not)
put_unit() {
  local dest="$SYSTEMD_DIR/$1.service" tmp
  tmp="$(mktemp)"
  render "$SRC/deploy/systemd/$1.service" >"$tmp"
  if [[ $DRY -eq 1 ]]; then
    say "would install $dest"
  else
    install -m 0644 "$tmp" "$(R "$dest")"
    say "installed $dest"
  fi
  rm -f "$tmp"
}

enable_unit() {
  local wants="$SYSTEMD_DIR/multi-user.target.wants"
  if [[ $DRY -eq 1 ]]; then
    say "would enable $1.service"
  elif [[ -n "$ROOT" ]]; then
    install -d -m 0755 "$(R "$wants")"
    ln -sfn "$SYSTEMD_DIR/$1.service" "$(R "$wants/$1.service")"
    say "enabled $1.service (symlink under $ROOT)"
  else
    systemctl enable "$1.service"
  fi
}

zenoh_source() {  # the JSON5 file installed as <etc>/zenoh/$1.json5
  local name="$1"
  if [[ $SECURE -eq 1 ]]; then
    [[ "$name" == ground ]] && name="ground-$GCS_ROLE"
    echo "$SRC/deploy/zenoh/secure/$name.json5"
  else
    [[ "$name" == ground ]] && name="ground-client"
    echo "$SRC/deploy/zenoh/$name.json5"
  fi
}

# ---- the steps ----
say "role $ROLE: prefix $PREFIX, config $ETC${ROOT:+, staged under $ROOT}$([[ $DRY -eq 1 ]] && echo ', dry run')"

# 1. the service user (a system account without login; the units run as it)
if [[ -n "$ROOT" ]]; then
  say "staging root: not creating user lars (create it on the target: useradd --system --user-group lars)"
elif id -u lars >/dev/null 2>&1; then
  say "user lars exists"
else
  run useradd --system --user-group --home-dir "$STATE_DIR" --no-create-home --shell /usr/sbin/nologin lars
fi

# 2. the venv and the package with this role's extras (no torch onboard: training is not a role)
mkdir_ 0755 "$PREFIX"
if [[ $VENV -eq 1 ]]; then
  PY="${PYTHON:-python3}"
  if [[ -n "$ROOT" ]]; then
    say "note: a venv is not relocatable; its scripts will point at $ROOT$PREFIX (use --no-venv for an image)"
  fi
  run "$PY" -m venv "$(R "$PREFIX/venv")"
  run "$(R "$PREFIX/venv/bin/python")" -m pip install --upgrade pip
  run "$(R "$PREFIX/venv/bin/python")" -m pip install "$SRC[$EXTRAS]"
else
  say "skipping the venv (--no-venv); the units expect $PREFIX/venv/bin/lars"
fi

# 3. configuration: service TOMLs, the environment file, Zenoh configs; never overwritten
mkdir_ 0755 "$ETC"
mkdir_ 0755 "$ETC/zenoh"
mkdir_ 0750 "$ETC/tls"
for c in "${CONFIGS[@]}"; do put_config "$SRC/deploy/config/$c.toml" "$ETC/$c.toml" 0644; done
put_config "$SRC/deploy/env/lars.env" "$ETC/lars.env" 0644
for z in "${ZENOH[@]}"; do put_config "$(zenoh_source "$z")" "$ETC/zenoh/$z.json5" 0644; done

if [[ $SECURE -eq 1 ]]; then
  missing=()
  for f in ca.pem "$TLS_HOST.pem" "$TLS_HOST.key"; do [[ -e "$(R "$ETC/tls/$f")" ]] || missing+=("$f"); done
  if [[ ${#missing[@]} -gt 0 ]]; then
    say "WARNING: $ETC/tls lacks ${missing[*]}; the services will not connect until they are there"
    say "         (python -m tools.certs --out DIR --hosts $TLS_HOST, then copy ca.pem, $TLS_HOST.pem, $TLS_HOST.key)"
  fi
fi

# 4. state: recordings and logs (the units get /var/lib/lars and /var/log/lars from systemd too)
mkdir_ 0750 "$STATE_DIR"
mkdir_ 0750 "$STATE_DIR/recordings"
if [[ -z "$ROOT" && $DRY -eq 0 ]]; then
  chown lars:lars "$STATE_DIR" "$STATE_DIR/recordings"
  chown -R root:lars "$ETC/tls" && chmod 0750 "$ETC/tls"
  find "$ETC/tls" -name '*.key' -exec chmod 0640 {} +
fi

# 5. systemd units of this role
if [[ ${#UNITS[@]} -gt 0 ]]; then
  mkdir_ 0755 "$SYSTEMD_DIR"
  for u in "${UNITS[@]}"; do put_unit "$u"; done
  if [[ -z "$ROOT" ]]; then run systemctl daemon-reload; fi
  if [[ $ENABLE -eq 1 ]]; then
    for u in "${UNITS[@]}"; do enable_unit "$u"; done
  fi
  say "start with: systemctl start ${UNITS[*]/%/.service}"
else
  say "no units for role $ROLE; run: $PREFIX/venv/bin/lars run monitor --config $ETC/monitor.toml"
fi
say "done"
