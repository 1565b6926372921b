"""`rmd-demo` (rmd_tf.demo.main): the whole pipeline on embedded synthetic and real data."""
