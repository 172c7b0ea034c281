"""The FS6D-DPM network: backbone, dense-prototype attention, Sinkhorn matching, the model and its loss."""
