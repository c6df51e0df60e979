"""The phone app as a process (``phonepilot onboard``): app.py the loop, backend.py the VIO process, vehicle.py
the GCS-facing vehicle, plans.py what it flies."""
