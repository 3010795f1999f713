"""Generic neural-network blocks shared by several methods: ConvLSTM, flow warping."""
