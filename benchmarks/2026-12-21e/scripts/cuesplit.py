import pickle, sys, numpy as np, cv2, torch
from oscd_core.change.cues import compute_cues, get_dense_features
from oscd_core.change.config import ChangeConfig
torch.set_num_threads(1)
name = sys.argv[1]
d = pickle.load(open(f'dump_{name}.pkl','rb'))
cfg = ChangeConfig.preset("cpu").cues
feat = get_dense_features(cfg)
acc = {}
for n in sorted(d['refined']):
    img, ren, gt = d['image'][n], d['render'][n], d['gt'][n]
    cc = compute_cues(img, ren, cfg, feat)
    px, fe = cc.pixel.numpy(), cc.feature.numpy()
    far = cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5) > 10
    fp = d['refined'][n] & ~gt & far
    fn = ~d['refined'][n] & gt
    for k, sel in (('fp_far', fp), ('tp', d['refined'][n] & gt), ('fn', fn), ('unch', ~gt & far & ~fp)):
        acc.setdefault(k, {'px': [], 'fe': []})
        acc[k]['px'].append(px[sel]); acc[k]['fe'].append(fe[sel])
for k, v in acc.items():
    p = np.concatenate(v['px']); f = np.concatenate(v['fe'])
    print(name, k, len(p), 'pix p10/50/90', np.round(np.percentile(p, [10, 50, 90]), 3), 'feat', np.round(np.percentile(f, [10, 50, 90]), 3))
