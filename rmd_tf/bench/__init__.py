"""`rmd-bench`: how fast this device trains, serves and feeds Relative DepthNet.

`flops` counts the model's FLOPs from its layers, `measure` times each part (device
peaks, training step, SavedModel inference, tf.data pipeline), `main` is the CLI that
runs the configurations and writes the table and the JSON.
"""
