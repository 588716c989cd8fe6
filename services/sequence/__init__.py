"""Sequences (thesis ch. 4): a map's database as ordered runs of frames, sequence descriptors
over windows of L frames (late fusion, SeqVLAD-style VLAD, SeqSLAM-style matching) and a
tracking filter for a stream of frames. Numpy only, so the gateway can run the tracker."""
