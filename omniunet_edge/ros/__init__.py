"""ROS 2 wing: message conversion for the node in ``deploy/ros2`` (:mod:`.messages`),
plain Python and tested without ROS."""
