# Keypoints and descriptors of one image (module 2).
# Arrays are flattened row-major; shapes are given in the comments.
std_msgs/Header header            # stamp and frame_id copied from the image
string image_id                   # unique id of the image, e.g. "drone1/000042"
string extractor                  # aliked | superpoint | sift
uint32 image_width                # pixels of the image the keypoints refer to
uint32 image_height
float32[] keypoints               # [N x 2] (x right, y down), pixels
float32[] scores                  # [N] detector confidence
uint32 descriptor_dim             # D
float32[] descriptors             # [N x D]
