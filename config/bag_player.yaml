# ROS 2 parameters of bag_player (PlayerConfig in wing_inspection/io/playback.py).
/**:
  ros__parameters:
    bag: ""
    topics: []
    namespace: ""
    remap: []
    rate: 1.0
    reliable: true
    depth: 50
    wait_for_subscribers: 1
    latched_subscribers: 0
    wait_timeout_s: 30.0
    ack_timeout_s: 10.0
    exit_when_done: true
