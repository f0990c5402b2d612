#!/usr/bin/env python
"""GCV curve of a LUMOS-LIN checkpoint (analysis record, session 6): rebuilds the
equations from the checkpoint's per-step sums and prints GCV(ridge) on a grid.
usage: .venv/bin/python gcv.py CHECKPOINT"""
import json, sys, numpy as np
def load(p):
    b=open(p,'rb').read(); nl=b.index(b'\n'); return json.loads(b[nl+1:])
def eqs(ck):
    X=[];Y=[]
    jobs=sorted(set(a['job'] for a in ck['accumulators']))
    for j in jobs:
        acc={a['role']:a['acc'] for a in ck['accumulators'] if a['job']==j}
        def cum(a):
            H,d=a['horizon'],a['dim']; s=np.array(a['sums']).reshape(H,d); c=np.array(a['counts'],float)[:,None]
            return np.cumsum(s/np.maximum(c,1),axis=0)
        T=cum(acc['target']); S=cum(acc['source']); H=T.shape[0]
        X.append(np.hstack([T, np.arange(1,H+1)[:,None]])); Y.append(S)
    return np.vstack(X), np.vstack(Y)
ck=load(sys.argv[1]); X,Y=eqs(ck); n=X.shape[0]
U,s,Vt=np.linalg.svd(X,full_matrices=False)
keep=s>1e-10*s[0]; U,s,Vt=U[:,keep],s[keep],Vt[keep]
UtY=U.T@Y; resid0=np.sum(Y**2)-np.sum(UtY**2)
print('n',n,'p',X.shape[1],'rank',keep.sum(),'s_max^2 %.3g'%s[0]**2)
for lam in [0,1e-4,1e-3,3e-3,1e-2,3e-2,1e-1,1,10]:
    f=s**2/(s**2+lam); r=resid0+np.sum(((1-f)[:,None]*UtY)**2); tr=f.sum()
    gcv=n*r/(n-tr)**2 if n>tr+1e-9 else float('inf')
    print('ridge %-7g  rss %.4g  df %.1f  gcv %.4g'%(lam,r,tr,gcv))
