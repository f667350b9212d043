"""Every model on three fixed scenes, speed against accuracy: ``python -m benchmarks.bench``
(the same as ``optical-models bench``; the engine is ``optical_models.app.bench``)."""
from optical_models.app.bench import main

if __name__ == "__main__":
    main()
