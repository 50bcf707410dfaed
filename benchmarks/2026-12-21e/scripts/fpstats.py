import pickle, sys, numpy as np, cv2
name = sys.argv[1]
d = pickle.load(open(f'dump_{name}.pkl','rb'))
tot = {}
def add(k, v): tot[k] = tot.get(k, 0) + int(v)
for n in sorted(d['refined']):
    img, ren, gt = d['image'][n], d['render'][n], d['gt'][n]
    far = cv2.distanceTransform((~gt).astype(np.uint8), cv2.DIST_L2, 5) > 10
    lr = np.log((img.mean(-1) + 0.02) / (ren.mean(-1) + 0.02))
    lr = cv2.GaussianBlur(lr.astype(np.float32), (0, 0), 2)
    for kind in ('online', 'refined'):
        mk = d[kind][n]
        fp = mk & ~gt
        add(f'{kind}_tp', (mk & gt).sum()); add(f'{kind}_fp', fp.sum()); add(f'{kind}_fn', (~mk & gt).sum())
        add(f'{kind}_fp_far', (fp & far).sum())
        add(f'{kind}_fp_far_darker', (fp & far & (lr < -0.15)).sum())
        add(f'{kind}_fp_far_brighter', (fp & far & (lr > 0.15)).sum())
        add(f'{kind}_fp_far_top', (fp & far & (np.arange(gt.shape[0])[:, None] < 60)).sum())
    add('gt', gt.sum())
print(name, tot)
