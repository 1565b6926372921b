"""`python -m rmd_tf.predict` is `rmd-predict`."""

from rmd_tf.predict.main import run

run()
