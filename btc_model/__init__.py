"""BtcDet detector (torch): sparse engine, occupancy network, backbone, heads, training, evaluation."""
