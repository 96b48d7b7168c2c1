"""Thresholds on landmark visibility and soft masks, named once.

MediaPipe gives each landmark a visibility in [0, 1] and the person a soft mask in [0, 1].
"""

#: A landmark counts as seen at visibility >= this: reported as seen, used for bone directions,
#: the back-view test and the landmark calibration.
LANDMARK_SEEN = 0.5
#: A landmark is used at all at visibility >= this (weighted by its visibility in the body fit,
#: placed in the garment-mask geometry); below it, it is ignored.
LANDMARK_USABLE = 0.3
#: Soft masks (MediaPipe's person mask, an image's alpha) are binarised at >= this.
MASK_THRESHOLD = 0.5
