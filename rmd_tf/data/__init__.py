"""Data: the manifest of view pairs, the tf.data pipeline, augmentation and demo data."""
