# Correspondences between the keypoints of two images (module 2).
std_msgs/Header header            # stamp of the later image
string image_id0
string image_id1
builtin_interfaces/Time stamp0    # header.stamp of image 0
builtin_interfaces/Time stamp1    # header.stamp of image 1
string matcher                    # lightglue | mutual_nn
uint32[] indices                  # [M x 2] pairs (index into image0 keypoints, index into image1 keypoints)
float32[] scores                  # [M] match confidence
