-- What a worker offers beyond its slots, as it registered: CPU cores, CUDA devices
-- (as its libtorch sees them) and free memory. The scheduler places trainings by
-- them (`[placement] train`); has_gpu stays, written as cuda_devices > 0.

ALTER TABLE workers ADD COLUMN cores INTEGER NOT NULL DEFAULT 0;
ALTER TABLE workers ADD COLUMN cuda_devices INTEGER NOT NULL DEFAULT 0;
ALTER TABLE workers ADD COLUMN free_memory_bytes INTEGER NOT NULL DEFAULT 0;

-- Workers before this version sent can_train false (unused then) and took every job:
-- restored at start-up, they keep doing so, as the CPU trainers they were.
UPDATE workers SET can_train = 1, cuda_devices = has_gpu;
