"""``anyvisloc bench``: the dispatcher (:mod:`.cli`, which names each benchmark module as a string)
and one module per benchmark (models, localizer, prior_noise, gallery, latency, soak, ray,
integrity, city, scale), with what benchmarks share: test images and the machine description
(:mod:`.benchkit`), the city-size map (:mod:`.citykit`) and the soak's parts
(:mod:`.soak_metrics`, :mod:`.soak_in_process`)."""

__all__ = ['benchkit', 'citykit', 'city', 'cli', 'gallery', 'integrity', 'latency', 'localizer', 'models',
           'prior_noise', 'ray', 'scale', 'soak', 'soak_in_process', 'soak_metrics']
