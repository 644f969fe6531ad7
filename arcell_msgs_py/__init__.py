"""The message contract: names, QoS, frames, schemas and conversions to standard ROS 2 messages.

Only standard interfaces cross the wire. Conversions are free, typed, symmetric
functions (``pose_to_msg`` / ``pose_from_msg``) in one module per message family.
"""
