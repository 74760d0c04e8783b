# Source me after `bash scripts/setup.sh`:  source scripts/env.sh
# Activates .venv, sources the colcon install of both packages (install/setup.bash: PYTHONPATH,
# LD_LIBRARY_PATH, AMENT_PREFIX_PATH, so that `import vdna_pr_msgs.msg` works)
# and puts the tools (vdna-pr-map, vdna-pr-eval, ..., vpr_node) on PATH.
_vdna_root=$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)
if [ ! -f "$_vdna_root/.venv/bin/activate" ] \
    || [ ! -f "$_vdna_root/install/vdna_pr_ros/share/vdna_pr_ros/package.xml" ] \
    || [ ! -f "$_vdna_root/install/vdna_pr_msgs/share/vdna_pr_msgs/package.xml" ]; then
  echo "vdna_pr_ros: not set up yet; run \`bash $_vdna_root/scripts/setup.sh\` first" >&2
  unset _vdna_root
  return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
source "$_vdna_root/.venv/bin/activate"
_vdna_shell=bash
[ -n "${ZSH_VERSION:-}" ] && _vdna_shell=zsh
# colcon's setup scripts read unset variables: relax `set -u` while they run
case $- in *u*) _vdna_u=1; set +u ;; *) _vdna_u= ;; esac
# shellcheck disable=SC1090
source "$_vdna_root/install/setup.$_vdna_shell"
[ -n "$_vdna_u" ] && set -u
case ":$PATH:" in
  *":$_vdna_root/install/vdna_pr_ros/lib/vdna_pr_ros:"*) ;;
  *) export PATH="$_vdna_root/install/vdna_pr_ros/lib/vdna_pr_ros:$PATH" ;;
esac
unset _vdna_root _vdna_shell _vdna_u
