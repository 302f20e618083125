"""TorchRL losses and population methods (PGLoss, QVACLoss, CEM, LSRS): not built yet, see issue 5."""
