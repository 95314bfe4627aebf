# Summary of one inspection (module 6); the full report lies in report_dir.
std_msgs/Header header            # frame_id: the aircraft frame
string schema_version             # version of report.json
string aircraft_id
DamageFinding[] findings
string report_dir                 # folder holding report.html and report.json
