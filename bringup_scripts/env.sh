# Sourced by run_demo.sh and run_tests.sh: bootstrap .venv, then the environment every PackItIn
# process runs in. DDS stays on this machine (LOCALHOST discovery), in a random domain of its
# own so that parallel runs never see each other.
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# PACKITIN_EXTRAS="ray": the optional extras to install too (run_tests.sh sets it).
bash "$repo/bringup_scripts/bootstrap.sh" ${PACKITIN_EXTRAS:+--with $PACKITIN_EXTRAS}
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
unset ROS_LOCALHOST_ONLY
ROS_DOMAIN_ID="$(( (RANDOM % 101) + 1 ))"
export ROS_DOMAIN_ID
export AMENT_PREFIX_PATH="$repo/.venv" MUJOCO_GL="${MUJOCO_GL:-egl}"
cd "$repo"
