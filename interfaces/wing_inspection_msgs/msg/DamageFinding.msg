# One region of the surface that departs from the reference (module 6).
uint8 PART_BACKGROUND=0
uint8 PART_LEFT_WING=1
uint8 PART_RIGHT_WING=2
uint8 PART_FUSELAGE=3
uint8 PART_TAIL=4
uint8 part                        # one of PART_*
string kind                       # dent | bump | paint
geometry_msgs/Point center        # centre in the aircraft frame, metres
float64 area_mm2                  # area of the region beyond tolerance
float64 depth_mm                  # max signed departure (negative: into the skin)
float64 extent_mm                 # largest dimension of the region
float64 confidence                # 0..1 from point density and view count
