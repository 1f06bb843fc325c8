"""vision_server: pixels to field poses (floor 2).

Camera sources (a device, a video file, a folder of images, a stream), calibration from the field markers, hat
(ArUco) and ball detection, the pure pipeline, and the vision node, which turns the sim's or a real camera's
frames into detections and robot poses. May import runtime/ and hardware/ only.
"""
