# bag_player parameters (teto_ros). Load with:
#   ros2 run teto_ros bag_player --ros-args -p bag:=/path/to/bag --params-file \
#     $(ros2 pkg prefix teto_ros)/share/teto_ros/config/bag_player.yaml   (installed copy)
bag_player:
  ros__parameters:
    bag: ""                      # bag to play: rosbag2 dir, .db3, .mcap or ROS 1 .bag (required)
    rate: 1.0                    # playback time factor [0.01 .. 1000]
    loop: false                  # play again when done
    start_offset_s: 0.0          # skip this many seconds from the bag start
    topics: ""                   # comma-separated topics; empty = every event and image topic
    wait_for_subscribers_s: 5.0  # wait up to this long for an event subscriber before playing
    paused: false                # hold playback; ros2 param set /bag_player paused false resumes
    exit_on_end: true            # shut down (exit 0) when the bag is done (ignored with loop)
    publish_clock: false         # publish the bag time on /clock (nodes with use_sim_time follow it)
    clock_hz: 100.0              # /clock publication rate, Hz of wall time [1 .. 1000]
