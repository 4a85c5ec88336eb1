"""Everything that talks to hardware or a wire: mocap streams, treadmills, capture/replay."""
