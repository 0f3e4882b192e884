name: gsplat
