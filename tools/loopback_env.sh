# Source this before starting matcher_node, replay_bag or any other rclpy process by hand:
# it keeps all DDS traffic on this machine (discovery on localhost, a domain id, and the Fast DDS
# profile with shared memory + UDPv4 on 127.0.0.1 only, no builtin transports).
_pv_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-77}"
export FASTRTPS_DEFAULT_PROFILES_FILE="$_pv_root/config/fastdds_loopback.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$_pv_root/config/fastdds_loopback.xml"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
unset _pv_root
