"""starbench.eval.bench: ``starbench bench ...`` timings (render, denoise, processing, the
pipeline, start-up), each as a ratio against its library floor where one exists."""
