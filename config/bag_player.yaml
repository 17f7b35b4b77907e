# bag_player parameters (teto_ros). Load with:
#   ros2 run teto_ros bag_player --ros-args --params-file config/bag_player.yaml -p bag:=bags/sample
bag_player:
  ros__parameters:
    bag: ""                      # bag to play: rosbag2 dir, .db3, .mcap or ROS 1 .bag (required)
    rate: 1.0                    # playback time factor [0.01 .. 1000]
    loop: false                  # play again when done
    start_offset_s: 0.0          # skip this many seconds from the bag start
    topics: ""                   # comma-separated topics; empty = every event and image topic
    wait_for_subscribers_s: 5.0  # wait up to this long for an event subscriber before playing
    exit_on_end: true            # shut down (exit 0) when the bag is done (ignored with loop)
